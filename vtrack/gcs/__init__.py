"""The ground station: ``client`` (MAVLink and companion commands), ``cli`` (the ``gcs``
command) and ``run`` (``sitl run``: one flight end to end, scored)."""
