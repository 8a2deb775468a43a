# Training length and exploration (docs/model.md §6), taken from the scenario by default.
episodes: ${scenario.train.episodes}
eps_init: 1.0
eps_end: 0.05
eps_anneal_iterations: ${scenario.train.eps_anneal_iterations}   # folders; converted to frames
eval_every_frames: 5000     # greedy evaluation on the validation folders during training (0 disables)
eval_episodes: 200
eval_seed: 1000003          # evaluation folders: disjoint from the training seed
final_eval_episodes: 1000   # evaluation of the final greedy policy (written to eval_summary.json)
weight_average_from: null   # stochastic weight averaging: from this fraction of `episodes` on, average the
                            # online weights at every validation; the average is validated and can be best.pt
                            # (checkpoints/averaged.pt holds the final average). null = off
progress_bar: true
num_threads: 1              # torch intra-op threads; 1 is fastest for these small batched ops on CPU (null = torch default)
