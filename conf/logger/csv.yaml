# Metrics CSV only (always written, whatever the backend).
backend: csv
log_every_frames: 2048
