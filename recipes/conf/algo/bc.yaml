# BC alone: AE-TD3's BC pre-training and nothing else (no env interaction; the ladder's BC rung).
# Everything is ae_td3.yaml's (same actor, demos, pre-training steps), so it is AE-TD3's starting point.
defaults:
  - ae_td3
  - _self_
name: bc
