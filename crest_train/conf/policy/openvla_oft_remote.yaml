# An OpenVLA-OFT deploy server (POST /act, LIBERO conventions). Images are black on the
# state-only default tasks; set policy.instruction to the task's language.
defaults:
  - policy_schema
type: openvla_oft_remote
url: http://127.0.0.1:8777
instruction: ""
