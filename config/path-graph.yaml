# Scenario path-graph: 4-link path-graph interference network, Bernoulli(0.495) arrivals; base controllers Max-Weight, Max-Egress-Rate and the fixed sets {1,3}, {2,4}, {1,4}; MER is delay optimal (Sec. 6.2, Table 2, Fig. 5a).
# ROS 2 parameters file shared by every node of the scenario (and by the offline experiment).
/**:
  ros__parameters:   # shared by every node: the simulator's noise blocks follow them too
    seed: 0
    episode_length: 30        # lt, ticks per episode
/**/plant:
  ros__parameters:
    plant: path_graph
    n_links: 4
    arrival_rates: [0.495]
    buffer: 500
/**/mixer:
  ros__parameters:
    controllers: [max_weight, max_egress, set_13, set_24, set_14]
    command_type: sensor_msgs/msg/JointState
    estimator: paper          # paper | two-sided | score
    learning_rate: 1.0e-4     # the paper appendix
    runs: 10
    rollouts: 10
    gamma: 0.9
/**/max_weight:
  ros__parameters:
    kind: queue
    policy: max_weight
    n_links: 4
/**/max_egress:
  ros__parameters:
    kind: queue
    policy: max_egress
    n_links: 4
/**/set_13:
  ros__parameters:
    kind: queue
    policy: fixed_set
    set: [1, 3]
    n_links: 4
/**/set_24:
  ros__parameters:
    kind: queue
    policy: fixed_set
    set: [2, 4]
    n_links: 4
/**/set_14:
  ros__parameters:
    kind: queue
    policy: fixed_set
    set: [1, 4]
    n_links: 4
