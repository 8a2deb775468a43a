# The bimodal setup's exploration (docs/model.md §6): ε anneals over 3000 folders.
# Added on top of conf/collector/default.yaml for scenario=bimodal (see conf/config.yaml).
eps_anneal_iterations: 3000
