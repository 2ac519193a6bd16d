# Flow (1-step TD), Table 2: the same learner with h = 1, with interventions.
train:
  method: fql_h1
  num_demos: 20
  bc_steps: 2000
  warmup_steps: 2000
  online_steps: 2000000
  steps_per_epoch: 20
  updates_per_epoch: 200
  buffer_capacity: 2000000
  eval_every: 10
  eval_episodes: 256
env:
  num_envs: 1024
agent:
  horizon: 1
