# No external logger; the metrics CSV is still written.
backend: none
log_every_frames: 2048
