# The stress setup's budget (docs/model.md §6): 500 episodes of 15 folders each.
# Added on top of conf/train/default.yaml for scenario=stress (see conf/config.yaml).
episodes: 500
