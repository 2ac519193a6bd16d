# HIL-SERL, Table 2: SAC (Gaussian, h = 1) with installer interventions and 50/50 demo/online
# batches. The demonstrations seed the offline buffer; there is no BC stage for SAC.
train:
  method: hil_serl
  num_demos: 20
  bc_steps: 0
  warmup_steps: 2000
  online_steps: 2000000
  steps_per_epoch: 20
  updates_per_epoch: 200
  buffer_capacity: 2000000
  eval_every: 10
  eval_episodes: 256
env:
  num_envs: 1024
