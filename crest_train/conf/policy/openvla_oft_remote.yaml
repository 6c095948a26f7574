# An OpenVLA-OFT deploy server (POST /act, LIBERO conventions). The run renders agentview and
# wrist (task.cameras, at task.image_size: 256 by default, OFT's eval size) and sends the task's
# language (LIBERO's, or policy.instruction when given) in every request.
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
