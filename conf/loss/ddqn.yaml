# Double DQN (online argmax, target value), masked in action selection and in the target.
gamma: 1.0
double_dqn: true
loss_function: l2           # l2 | l1 | smooth_l1
tau: 0.001                  # SoftUpdate: target <- (1 - tau) target + tau online
impl: fused                 # fused (same maths, less per-update overhead) | torchrl (DQNLoss + SoftUpdate as is)
bootstrap: greedy           # greedy: the online argmax at s' (Double DQN) | rule: the rule's choice at s'
                            #   (learns the rule's own Q; needs network.prior=makespan and impl=fused)
