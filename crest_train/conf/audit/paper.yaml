# The paper's main grid (CREST §V): late phases, robot-joint sigma {0.01, 0.03, 0.1, 0.2} rad,
# three noise seeds: 1 + 4 x 3 = 13 rollouts per matched state. Use demos.n_audit to reach the
# paper's 85 states (e.g. task=suite_default demos.n_audit=12 -> 96 candidates).
defaults:
  - audit_schema
phases: [0.5, 0.75]
family: robot_joint
sigmas: [0.01, 0.03, 0.1, 0.2]  # rad
n_seeds: 3
buffer_steps: 40
official_starts: 50
full_horizon: true
oracles: [oracle_suffix, oracle_tracking]
start_sigmas: [0.01, 0.03]  # the paper's start slice: sigma {0, 0.01, 0.03}
policy_reached: true  # the paper's policy-reached held-out probe
