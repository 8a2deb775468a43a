# rollout / rollout_hedged: a look-ahead over the replan rule / over dispatch_hedged
# (hrc_torchrl/schedulers/lookahead.py; rollout: setup 1; rollout_hedged: setup 1 and shifts,
# each continuation ending with the folder of its decision)
samples: 64           # simulated futures per state, shared by its candidates (>= 2)
z: 2.0                # override the rule only where the paired gain exceeds z standard errors
seed: 50000           # the look-ahead's own generator (re-seeded for every chunk of max_envs)
max_envs: 16384       # simulated envs stepped at once (memory bound; >= samples)
max_tries: 128        # rejection draws for the operator's task in progress
