every_frames: 50000         # write last.pt every this many frames (atomic: temp file + rename)
save_buffer: true           # include the replay buffer in last.pt (exact-ish resume)
keep_best: true             # also write best.pt: the policy with the best greedy return on the
                            # validation folders (train.eval_seed) seen at the periodic evaluations
best_gate: auto             # mean | paired | auto. paired: a later validation replaces the
                            # first one (frame 0) in best.pt only if its per-folder returns minus
                            # the first's have a paired 95 % interval above 0 (and it beats the
                            # best mean so far); auto: paired where the untrained network is a
                            # rule (network.prior=makespan), else mean
