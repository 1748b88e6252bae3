# The acceptance schedule (tests/test_compose.py): 8 robots, 16 steps.
# 50 % loss on every agent for 5 steps, the swarm partitioned in two for 5 steps,
# robot 3 killed at step 8 and restarted at step 12.
faults:
  - {at: 2, for: 5, loss: 0.5}
  - {at: 4, for: 5, partition: [[0, 1, 2, 3], [4, 5, 6, 7]]}
  - {at: 8, kill: 3}
  - {at: 12, restart: 3}
