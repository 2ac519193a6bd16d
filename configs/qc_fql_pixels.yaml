# Ours (full) from pixels: QC-FQL (h = 10) with installer control sharing, the policy seeing the
# wrist and side cameras (128x128 RGB) plus the 18-D proprio through the ResNet-10 encoder, with
# random-crop augmentation (agent.augment_pad). One encoder, shared by teacher, student and
# critic. GPU scale, compilation included (pixels, 20 demos, seed 0; experiments/RESULTS.md): one
# H100 reached 92.2% held out (128 episodes) 9.2 min after launch (an 8-min limit; the same
# policy on the same starts had given 87.5% just before); one H200 reached 95.3% at 10.3 min
# and 100% at 12.3 min.
#
# Memory. One pixel observation is ~96 KiB (98,376 bytes: two 128x128x3 uint8 images + 18 float32),
# stored once per step (next frames are not duplicated; README, Pixel observations):
#   online buffer  200,000 x ~96 KiB             ~19.7 GB
#   final frames   24 per world x 256 worlds     ~0.6 GB  (replay.init: rows // 32 for images)
#   demos          20 worlds x 600 steps          ~1.2 GB  (room for 20 full-length episodes)
# ~21.5 GB. The collection program updates the buffer in place (it is donated). Measured on one
# H100: a 30.3 GiB peak with the encoders' activations, 20.5 GiB in use between epochs
# (system/device_peak_gib; experiments/RESULTS.md). 200,000 is also HIL-SERL's buffer size.
train:
  method: qc_fql
  num_demos: 20
  bc_steps: 2000
  warmup_steps: 5120            # one epoch of 256 worlds x 20 steps
  online_steps: 1000000
  steps_per_epoch: 20
  updates_per_epoch: 300        # UTD 300 / (256 x 20) ~ 0.06; 3.5 s of updates per 1.3 s of collection
  buffer_capacity: 200000       # see Memory above
  checkpoint_buffer: false      # a ~20 GB buffer per checkpoint would fill the disk
  eval_every: 15                # an evaluation (128 rendered episodes) costs about 4 epochs
  eval_episodes: 128            # rendered too: kept smaller than the state config's 256
  time_limit_min: 60            # the issue's budget: checkpoint and final eval after an hour
env:
  num_envs: 256
  obs_mode: pixels
agent:
  horizon: 10
  augment_pad: 4                # DrQ / HIL-SERL: 4 px edge padding, per-sample random crop
  encoder:
    shared: true                # one forward per observation instead of five: 2.58x per update
    # float32: bfloat16 (`dtype: bfloat16`) made a run's updates 1.40x faster, but that run
    # learned in more env steps (17.2% against 53.9% held out at 81,920) and passed 90% no
    # sooner (one seed each, H200; experiments/RESULTS.md)
    dtype: float32
