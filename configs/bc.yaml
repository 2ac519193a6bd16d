# BC, Table 2: the flow chunk policy (h = 10) behaviour-cloned on the demonstrations only.
train:
  method: bc
  num_demos: 20
  bc_steps: 20000
  eval_episodes: 256
env:
  num_envs: 64
agent:
  policy:
    horizon: 10
