# The shift setup's budget: 600 episodes of 10 folders each (6000 folders, as in setup 1).
# Added on top of conf/train/default.yaml for scenario=shift (see conf/config.yaml).
episodes: 600
