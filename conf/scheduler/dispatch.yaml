# dispatch (and the expected times of dispatch_greedy and rollout)
rule: replan          # `dispatch`'s rule: replan (re-solve on expected times at each decision) | greedy
expected_times: model # model: Monte Carlo mean of the scenario's model | nominal: assembly means
samples: 20000        # Monte Carlo size for expected_times=model
seed: 25000
