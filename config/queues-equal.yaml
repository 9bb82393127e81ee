# Scenario queues-equal: two queues, one server, equal Bernoulli arrivals (0.49, 0.49): the 50/50 mixture of 'always queue 1' and 'always queue 2' stabilises, neither alone does (Sec. 6.2, Fig. 4a).
# ROS 2 parameters file shared by every node of the scenario (and by the offline experiment).
/**:
  ros__parameters:   # shared by every node: the simulator's noise blocks follow them too
    seed: 0
    episode_length: 30        # lt, ticks per episode
/**/plant:
  ros__parameters:
    plant: two_queues
    arrival_rates: [0.49, 0.49]
    buffer: 500
/**/mixer:
  ros__parameters:
    controllers: [always_q1, always_q2]
    command_type: sensor_msgs/msg/JointState
    estimator: paper          # paper | two-sided | score
    learning_rate: 1.0e-4     # the paper appendix
    runs: 10
    rollouts: 10
    gamma: 0.9
/**/always_q1:
  ros__parameters:
    kind: queue
    policy: always
    queue: 1
/**/always_q2:
  ros__parameters:
    kind: queue
    policy: always
    queue: 2
