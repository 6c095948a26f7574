# The CREST audit (the default): phases {0, .25, .5, .75} by prefix replay, expert-suffix
# validity, zero-action sanity, robot-joint sigmas, both oracles (open-loop expert suffix and
# EEF tracking), the full-horizon control on the base stage, perturbed official starts.
defaults:
  - audit_schema
phases: [0.0, 0.25, 0.5, 0.75]
family: robot_joint
sigmas: [0.01, 0.03, 0.1]  # rad
n_seeds: 2
buffer_steps: 40
official_starts: 50
full_horizon: true
oracles: [oracle_suffix, oracle_tracking]
start_sigmas: [0.03]  # rad, arm joints of the official initial state
