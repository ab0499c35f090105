train:
  epochs: 200
  switch_epoch: 40
  switch_trigger: epoch
  min_switch_epoch: 0
  switch_samples: 300
  switch_samples_kind: moved
  plateau_smooth: 1
  plateau_epochs: 10
  plateau_delta: 0.02
  plateau_indicator: success
  resets: 1
  reset_plateau_epochs: 0
  reset_warmup_updates: 0
  target_clip: reward
  updates_per_episode: 40.0
  method: sparse
  dense_reward: r3
  zenoh_config: null
  mode: null
  connect: []
  listen: []
  multicast: true
  run: sparse-s0
  profile: cpu
  log_level: info
  env: FetchPickAndPlace-v4
  seed: 0
  noise: 0.0
  actors: 2
  device: cpu
  torch_threads: 1
  branch_from: null
  runs_dir: /work/main/docs/results/pick-200
  hub: tcp/127.0.0.1:45529
  track: null
  overrides: []
replay:
  start: 3
  seed_stream: 0
  updates_per_episode: 40.0
  method: sparse
  dense_reward: r3
  zenoh_config: null
  mode: null
  connect:
  - tcp/127.0.0.1:45529
  listen: []
  multicast: true
  run: sparse-s0
  profile: cpu
  log_level: info
  env: FetchPickAndPlace-v4
  capacity: 1000000
  her_k: 4
  reward_noise: 0.0
  min_size_to_sample: 1000
  error_buffer: null
  rate_limit: true
  max_batch_size: 8192
  max_payload_bytes: 16777216
  record: /work/main/docs/results/pick-200/sparse-s0/episodes.mcap
  load:
  - /work/main/docs/results/pick-200/sparse-s0/episodes-1.mcap
  - /work/main/docs/results/pick-200/sparse-s0/episodes-2.mcap
  - /work/main/docs/results/pick-200/sparse-s0/episodes.mcap
  id: '0'
  seed: 0
learner:
  epochs: 200
  switch_epoch: 40
  switch_trigger: epoch
  min_switch_epoch: 0
  switch_samples: 300
  switch_samples_kind: moved
  plateau_smooth: 1
  plateau_epochs: 10
  plateau_delta: 0.02
  plateau_indicator: success
  resets: 1
  reset_plateau_epochs: 0
  reset_warmup_updates: 0
  target_clip: reward
  method: sparse
  dense_reward: r3
  zenoh_config: null
  mode: null
  connect:
  - tcp/127.0.0.1:45529
  listen: []
  multicast: true
  run: sparse-s0
  profile: cpu
  log_level: info
  env: FetchPickAndPlace-v4
  device: cpu
  torch_threads: 1
  seed: 0
  episodes_per_epoch: 50
  eval_episodes: 30
  batch_size: 256
  hidden_sizes:
  - 256
  - 256
  - 256
  gamma: 0.98
  polyak: 0.95
  actor_lr: 0.001
  critic_lr: 0.001
  policy_delay: 2
  target_noise: 0.2
  target_noise_clip: 0.5
  action_l2: 1.0
  norm_eps: 0.01
  norm_clip: 5.0
  weights_every: 20
  prefetch: 4
  eval_timeout_s: 60.0
  out_dir: /work/main/docs/results/pick-200/sparse-s0
  resume: true
  branch_from: null
actor:
  start: 3
  seed_stream: 0
  zenoh_config: null
  mode: null
  connect:
  - tcp/127.0.0.1:45529
  listen: []
  multicast: true
  run: sparse-s0
  profile: cpu
  log_level: info
  env: FetchPickAndPlace-v4
  n: 2
  seed: 0
  id_prefix: null
  action_noise: 0.2
  random_eps: 0.3
  obs_noise: 0.0
  max_restart_backoff_s: 10.0
provenance:
- start: 0
  resumed: false
  branch_from: null
  started: 2026-12-22T06:20:39+0000
  d2sr: 0.1.0
  git_commit: 73cbf5fd94a5e65a1704e0c80ad46f9034eda615
  git_dirty: false
  python: 3.11.7
  packages:
    torch: 2.13.0+cpu
    mujoco: 3.11.0
    gymnasium-robotics: 1.4.2
    gymnasium: 1.4.0
    eclipse-zenoh: 1.10.2
    numpy: 2.4.6
  host: vm
  cpu: AMD EPYC
  cores: 2
  device: cpu
  gpu: null
- start: 1
  resumed: true
  branch_from: null
  started: 2026-12-22T06:34:29+0000
  d2sr: 0.1.0
  git_commit: 73cbf5fd94a5e65a1704e0c80ad46f9034eda615
  git_dirty: false
  python: 3.11.7
  packages:
    torch: 2.13.0+cpu
    mujoco: 3.11.0
    gymnasium-robotics: 1.4.2
    gymnasium: 1.4.0
    eclipse-zenoh: 1.10.2
    numpy: 2.4.6
  host: vm
  cpu: AMD EPYC
  cores: 2
  device: cpu
  gpu: null
- start: 2
  resumed: true
  branch_from: null
  started: 2026-12-22T08:52:28+0000
  d2sr: 0.1.0
  git_commit: 73cbf5fd94a5e65a1704e0c80ad46f9034eda615
  git_dirty: false
  python: 3.11.7
  packages:
    torch: 2.13.0+cpu
    mujoco: 3.11.0
    gymnasium-robotics: 1.4.2
    gymnasium: 1.4.0
    eclipse-zenoh: 1.10.2
    numpy: 2.4.6
  host: vm
  cpu: AMD EPYC
  cores: 2
  device: cpu
  gpu: null
- start: 3
  resumed: true
  branch_from: null
  started: 2026-12-22T11:51:46+0000
  d2sr: 0.1.0
  git_commit: 73cbf5fd94a5e65a1704e0c80ad46f9034eda615
  git_dirty: false
  python: 3.11.7
  packages:
    torch: 2.13.0+cpu
    mujoco: 3.11.0
    gymnasium-robotics: 1.4.2
    gymnasium: 1.4.0
    eclipse-zenoh: 1.10.2
    numpy: 2.4.6
  host: vm
  cpu: AMD EPYC
  cores: 2
  device: cpu
  gpu: null
