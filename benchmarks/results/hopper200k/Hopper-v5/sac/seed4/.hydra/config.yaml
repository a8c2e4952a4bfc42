seed: 4
device: cpu
resume: null
compile: true
compile_backend: inductor
cudagraphs: false
env:
  name: Hopper-v5
  backend: auto
  frame_skip: 1
  max_episode_steps: null
  reward_scale: 1.0
algo:
  name: sac
  gamma: 0.99
  tau: 0.005
  actor_lr: 0.0003
  critic_lr: 0.0003
  alpha_lr: 0.0003
  alpha_init: 1.0
collector:
  total_frames: 200000
  init_random_frames: 10000
  frames_per_batch: 100
  env_per_collector: 1
  kind: sync
  num_workers: 2
  ray_address: null
replay_buffer:
  size: 1000000
optim:
  batch_size: 256
  utd_ratio: 1.0
  max_grad_norm: null
network:
  hidden_sizes:
  - 256
  - 256
  activation: relu
logger:
  backend: csv
  project: torchrl-cdpp
  exp_name: null
  group: null
  mode: online
  eval_iter: 5000
  eval_episodes: 5
  video: false
checkpoint:
  interval: 5000
  save_buffer: true
  buffer_dir: /root/.cache/torchrl_cdpp/replay/hopper200k/Hopper-v5/sac/seed4
