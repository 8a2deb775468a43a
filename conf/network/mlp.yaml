# Q-network: MLP obs -> Q(s, a) for the T+1 actions.
num_cells: [32, 32]
activation: relu            # relu | tanh | elu
