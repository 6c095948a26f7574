# The thin CREST audit of issue 2 (what the session-1 records used): prefix replay,
# expert-suffix validity, robot-joint sigmas, the open-loop suffix oracle only.
defaults:
  - audit_schema
phases: [0.25, 0.5, 0.75]
family: robot_joint
sigmas: [0.01, 0.03, 0.1]  # rad
n_seeds: 2
buffer_steps: 40
official_starts: 50
full_horizon: false
oracles: [oracle_suffix]
start_sigmas: []
