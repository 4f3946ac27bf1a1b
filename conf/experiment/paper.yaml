# @package _global_
# The paper's text: 400 training episodes of 200 steps, 20 test episodes of 200 steps.
scenario:
  max_steps: 200
trainer:
  episodes: 400
eval:
  episodes: 20
