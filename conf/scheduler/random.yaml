# random: uniform over the valid actions
seed: 30000
