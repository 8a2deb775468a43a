# The stress_fatigue setup's budget: 500 episodes of 15 folders each, as for `stress`.
# Added on top of conf/train/default.yaml for scenario=stress_fatigue (see conf/config.yaml).
episodes: 500
