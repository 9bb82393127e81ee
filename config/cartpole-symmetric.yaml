# Scenario cartpole-symmetric: cartpole (gymnasium CartPole-v1 dynamics) with {K_opt - Delta, K_opt + Delta}: neither gain stabilises the pole alone, the mixture does (Sec. 6.1, Fig. 3b, Table 1).
# ROS 2 parameters file shared by every node of the scenario (and by the offline experiment).
/**:
  ros__parameters:   # shared by every node: the simulator's noise blocks follow them too
    seed: 0
    # lt = 200 and gamma = 0.995, not the paper's 30 and 0.9: in 30 ticks (0.6 s) no gain drops
    # the pole, and the learner runs to the wrong corner (see README, Results).
    episode_length: 200       # lt, ticks per episode
/**/plant:
  ros__parameters:
    plant: cartpole
    force_mag: 10.0
/**/mixer:
  ros__parameters:
    controllers: [k_minus, k_plus]
    command_type: geometry_msgs/msg/WrenchStamped
    estimator: paper
    learning_rate: 1.0e-4
    rescale: 10.0             # the cartpole appendix: g <- 10 g / ||g||
    runs: 10
    rollouts: 10
    gamma: 0.995
/**/k_minus:
  ros__parameters:
    kind: linear_feedback
    gain_mode: lqr_minus_delta
    delta: symmetric
/**/k_plus:
  ros__parameters:
    kind: linear_feedback
    gain_mode: lqr_plus_delta
    delta: symmetric
