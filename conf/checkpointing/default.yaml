every_frames: 50000         # write last.pt every this many frames (atomic: temp file + rename)
save_buffer: true           # include the replay buffer in last.pt (exact-ish resume)
keep_best: true             # also write best.pt: the policy with the best greedy return on the
                            # validation folders (train.eval_seed) seen at the periodic evaluations
