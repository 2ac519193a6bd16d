# Ours (No Interv.), Table 2: QC-FQL (h = 10) without installer interventions.
train:
  method: qc_fql_no_interv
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
  horizon: 10
