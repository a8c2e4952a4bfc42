seed: 0
device: cpu
resume: null
compile: false
cudagraphs: false
env:
  name: Pendulum-v1
  backend: auto
  frame_skip: 1
  max_episode_steps: null
algo:
  name: td3
  gamma: 0.99
  tau: 0.005
  actor_lr: 0.0003
  critic_lr: 0.0003
  exploration_noise_std: 0.1
  policy_noise: 0.2
  noise_clip: 0.5
  policy_delay: 2
collector:
  total_frames: 400
  init_random_frames: 200
  frames_per_batch: 100
  env_per_collector: 1
  kind: sync
  num_workers: 2
  ray_address: null
replay_buffer:
  size: 1000000
optim:
  batch_size: 64
  utd_ratio: 1.0
  max_grad_norm: null
network:
  hidden_sizes:
  - 32
  - 32
  activation: relu
logger:
  backend: csv
  project: torchrl-cdpp
  exp_name: null
  group: null
  mode: online
  eval_iter: 400
  eval_episodes: 1
  video: false
checkpoint:
  interval: 50000
  save_buffer: false
