# The embedded default of `python -m iil_jax.train`: the full method (QC-FQL with installer
# interventions) at a size that finishes in a few minutes on a 2-core CPU. It demonstrates the
# whole protocol end to end, not the paper's numbers: see qc_fql.yaml for the GPU-scale run.
train:
  method: qc_fql
  num_demos: 4
  bc_steps: 3000
  warmup_steps: 160
  online_steps: 480
  steps_per_epoch: 20
  updates_per_epoch: 20
  buffer_capacity: 20000
  eval_every: 0
  eval_episodes: 4
env:
  num_envs: 4
  horizon: 150          # 15 s episodes keep CPU evaluation short
agent:
  horizon: 10
  actor_hidden_dims: [128, 128]
  critic_hidden_dims: [128, 128]
  batch_size: 64
