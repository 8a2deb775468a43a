every_frames: 50000         # write last.pt every this many frames (atomic: temp file + rename)
save_buffer: true           # include the replay buffer in last.pt (exact-ish resume)
