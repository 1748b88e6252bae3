# An example fault schedule for an 8-robot run of at least 16 steps (every kind once).
#   swarm run --robots 8 --steps 16 --iters 10 --faults faults/example.yaml
#   swarm compose-run --robots 8 --steps 16 --iters 10 --faults faults/example.yaml
# Steps count from 1; a fault with `for: N` is active at steps at..at+N-1 and lifted at
# the start of step at+N. See docs/design/faults.md and docs/compose.md.
faults:
  - {at: 2, for: 3, loss: 0.3, robots: [0, 1, 2]}         # 30 % loss on three robots
  - {at: 2, for: 2, loss: 0.8, from: [5], to: [6, 7]}     # robot 5's batches to 6 and 7
  - {at: 3, for: 4, burst: 4, bad_share: 0.25, from: [7]}  # robot 7's: bursts of 4 iterations
  - {at: 3, for: 4, delay: 40, jitter: 10, robots: [4]}   # 40 +- 10 ms on robot 4
  - {at: 4, for: 2, rate: 200kbit, robots: [2]}           # robot 2's egress capped (kernel)
  - {at: 5, for: 3, partition: [[0, 1, 2, 3], [4, 5, 6, 7]], note: "two valleys"}
  - {at: 6, for: 2, pause: 6}                             # frozen for two steps
  - {at: 8, kill: 3}                                      # killed ...
  - {at: 12, restart: 3}                                  # ... and back: rejoins, catches up
