# The vtrack image: every process (vehicle, companion, ground station, router) runs from it.
#   docker build -f docker/Dockerfile -t vtrack .
#   docker run --rm -v "$PWD/runs:/app/runs" vtrack sitl model leader-follow
# As separate containers over zenoh (docs/DEPLOY.md):
#   docker compose -f docker/compose.yaml up --build          # gcs attaches to the vehicle
#   docker compose -f docker/compose.router.yaml up --build   # everyone through `sitl router`
# No ENTRYPOINT: a compose `command:` (or `docker run vtrack CMD...`) is the whole command.
FROM python:3.11-slim
WORKDIR /app
COPY pyproject.toml README.md ./
COPY vtrack vtrack
RUN pip install --no-cache-dir .
EXPOSE 7447
CMD ["sitl", "--help"]
