# Population model fitted by `python -m hrc_torchrl.fit` from recorded_synthetic.csv
# assembly 'folder' (eaae11585306); 1387 operator executions, 6 operators, 120 folders
# learning_floor held fixed; experience = the recorded folder range [0, 20]
# interruptions: none detected (the fitted mean delay fell below 0.138 min, 0.25 x the median duration: task-level noise): rate 0
# fatigue: not fitted: no stress column
# sd_operator: 95 % bootstrap interval over operators [0.0287, 0.1291] (B = 200)
# sd_folder: 95 % bootstrap interval over operators [0.07088, 0.08723] (B = 200)
# sd_operator_task: 95 % bootstrap interval over operators [0.0141, 0.05636] (B = 200)
# learning_slope: 95 % bootstrap interval over operators [-0.01598, -0.008041] (B = 200)
kind: population
task_means: {1: 0.545207, 2: 0.733571, 3: 0.345545, 4: 1.05102, 5: 0.543261, 6: 0.54594, 7: 0.353542,
  8: 1.0295, 9: 0.710464, 10: 0.541933, 12: 0.619088, 13: 0.310063, 14: 1.01238}
task_log_sd: {1: 0.1217, 2: 0.119075, 3: 0.118784, 4: 0.128988, 5: 0.113754, 6: 0.119989, 7: 0.105889,
  8: 0.113286, 9: 0.116242, 10: 0.122693, 12: 0.115832, 13: 0.130553, 14: 0.121929}
sd_operator: 0.102461
sd_folder: 0.0792532
sd_operator_task: 0.0464711
learning_slope: -0.0112726
learning_floor: 0.75
experience: [0.0, 20.0]
fatigue: 0.0
interruption_rate: 0.0
interruption_minutes: 1.0
