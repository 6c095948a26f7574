# An OpenVLA-OFT deploy server (POST /act, LIBERO conventions). Images are black on the
# state-only default tasks; set policy.instruction to the task's language.
# Our own server in OFT's convention (`python -m crest_train.policies.serve --convention libero`)
# can stand in for it: state policies need policy.send_obs=true (observation.* arrays beyond
# OFT's body); policy.binarize_gripper=false keeps the served gripper command as it is.
defaults:
  - policy_schema
type: openvla_oft_remote
url: http://127.0.0.1:8777
instruction: ""
binarize_gripper: true
send_obs: false
