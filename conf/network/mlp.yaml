# Q-network: MLP obs -> Q(s, a) for the T+1 actions.
num_cells: [32, 32]
activation: relu            # relu | tanh | elu
# Beyond the paper: none | makespan. makespan = Q is the `dispatch` rule's certainty-equivalent
# estimate plus the MLP as a learned residual (needs env.obs_mode=planning; the MLP's output layer
# starts at zero, so the untrained greedy policy is `dispatch`).
prior: none
tie_break: 1.0e-5           # prior=makespan: minutes, the rule's tie-break (exclusive tasks first, then the longest)
dueling: false              # true: dueling heads, Q = V(s) + A(s, a) - mean A (the last num_cells entry is the shared feature width)
