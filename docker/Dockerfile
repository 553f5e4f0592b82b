# The vtrack image: every process (vehicle, companion, ground station) runs from it.
# The compose file for running them as separate containers arrives with the
# ground-station issue; for now the image runs the model flight:
#   docker build -f docker/Dockerfile -t vtrack .
#   docker run --rm -v "$PWD/runs:/app/runs" vtrack sitl model leader-follow
FROM python:3.11-slim
WORKDIR /app
COPY pyproject.toml README.md ./
COPY geometry geometry
COPY scenario scenario
COPY simulator simulator
COPY autopilot autopilot
COPY gcs gcs
COPY scenarios scenarios
RUN pip install --no-cache-dir -e .
CMD ["sitl", "--help"]
