# Training budget, validation and the final evaluation (docs/model.md §6). A scenario whose setup
# trains for another budget has its own file in conf/train/scenario/ (scenario=stress:
# conf/train/scenario/stress.yaml), added on top of this one; `train.episodes=...` wins over both.
episodes: 6000              # training length (episodes)
eval_every_frames: 5000     # greedy evaluation on the validation folders during training (0 disables)
eval_episodes: 200
eval_seed: 1000003          # evaluation folders: disjoint from the training seed
final_eval_episodes: 1000   # evaluation of the final greedy policy (written to eval_summary.json)
weight_average_from: null   # stochastic weight averaging: from this fraction of `episodes` on, average the
                            # online weights at every validation; the average is validated and can be best.pt
                            # (checkpoints/averaged.pt holds the final average). null = off
progress_bar: auto          # a tqdm bar of episodes: true | false | auto (only when stderr is a terminal, never in a multirun)
num_threads: 1              # torch intra-op threads; 1 is fastest for these small batched ops on CPU (null = torch default)
