# Population model fitted by `python -m hrc_torchrl.fit` from recorded_synthetic.csv
# assembly 'folder' (eaae11585306); 1388 operator executions, 6 operators, 120 folders
# learning_floor held fixed; experience = the recorded folder range [0, 20]
# sd_operator: 95 % bootstrap interval over operators [0.02198, 0.1289] (B = 200)
# sd_folder: 95 % bootstrap interval over operators [0.07165, 0.08729] (B = 200)
# learning_slope: 95 % bootstrap interval over operators [-0.01612, -0.008065] (B = 200)
kind: population
task_means: {1: 0.523056, 2: 0.728307, 3: 0.350949, 4: 1.05616, 5: 0.528521, 6: 0.543352, 7: 0.353776,
  8: 1.05329, 9: 0.710008, 10: 0.537216, 12: 0.634765, 13: 0.306429, 14: 1.01434}
task_log_sd: {1: 0.138527, 2: 0.1213, 3: 0.131729, 4: 0.137215, 5: 0.121963, 6: 0.141966, 7: 0.114065,
  8: 0.117887, 9: 0.121543, 10: 0.132959, 12: 0.121472, 13: 0.141139, 14: 0.135409}
sd_operator: 0.101292
sd_folder: 0.0798194
learning_slope: -0.0113454
learning_floor: 0.75
experience: [0.0, 20.0]
fatigue: 0.0
