env: find-goal
method: scalecomm
init: method
init_ckpt: ''
wire: method
freeze_encoder: false
encoder_lr_scale: 1.0
seed: 4
world:
  layout: small
  episode_steps: 300
  num_candidates: 8
  seed: 0
  physics:
    step_seconds: 1.0
    substeps: 5
    max_speed: 1.0
    max_accel: 1.5
    arrive_radius: 0.35
    yield_distance: 1.2
    yield_cone_deg: 60.0
    sidestep: 0.35
    lookahead_cells: 2
  tasks:
    arrival_rate: 0.4
    arrival_rate_per_robot: 0.025
    initial_tasks: 2
    candidate_pool: 0
    max_open_tasks: 20
    claims: race
    patience: 15
  rewards:
    assign: 0.1
    pickup: 0.5
    deliver: 1.0
    unassigned: -0.05
    collision: -0.2
    conflict: -0.1
    invalid: -0.05
  lidar:
    beams: 360
    range_max: 8.0
    range_min: 0.05
    noise_std: 0.01
    bins: 36
  observation:
    private: true
    age_scale: 100.0
grid: {}
num_envs: 64
rollout_steps: 64
iterations: 1500
epochs: 4
minibatch_size: 512
num_minibatches: 4
minibatch_by: sequences
seq_len: 16
lr: 0.0005
anneal_lr: true
gamma: 0.99
gae_lambda: 0.95
clip_coef: 0.2
clip_vloss: false
ent_coef: 0.01
vf_coef: 0.5
max_grad_norm: 0.5
clip_message_apart: true
norm_adv: true
target_kl: 0.0
team_reward: 0.0
aux_steps: 32
aux_copies: 16
policy:
  memory: gru
  memory_dim: 128
  per_agent: method
  warehouse:
    encoder:
      latent_dim: 192
      message_dim: 32
      hidden_dim: 192
      self_dim: 64
      slot_dim: 64
      scan_encoder: conv
      scan_channels: 16
      scan_dim: 64
    attn_dim: 64
    task_value_dim: 64
    msg_attn_dim: 32
    msg_value_dim: 32
    hidden_dim: 128
    pointer_dim: 64
    slot_messages: true
    slot_prior: true
    task_bias: true
    task_bias_beta: 1.0
    task_bias_dim: 32
    proto_temperature: 0.1
  grid:
    hidden: 64
    reader: 64
    trunk: 64
    agent_id: true
    own_message: true
methods:
  comm:
    message_dim: 0
    head_hidden: 32
    dial_sigma: 2.0
    aux_coef: 1.0
    num_prototypes: 16
    delay: 1
  scalecomm:
    aux_coef: 0.1
    aux_k: 1
    aux_tau: 0.1
    predictor_hidden: 64
    schedule:
      enabled: true
      schedule: cosine
      start: 0.1
      end: 1.0
      ramp: 0.5
  cacl:
    tau: 0.1
    window: 2
    coef: 0.5
    chunks: 8
    chunk_steps: 8
pretrain:
  copies: 64
  steps: 128
  epochs: 10
  batch_size: 384
  lr: 0.001
  loss:
    tau: 0.1
    proto_tau: 0.1
    num_prototypes: 16
    sinkhorn_eps: 0.05
    sinkhorn_iters: 3
    queue_size: 1024
    ema_momentum: 0.99
    cpc_k: 1
    predictor_hidden: 64
    queue_denominator_includes_positive: false
    alpha: 1.0
    beta: 0.5
    gamma: 0.8
    delta: 0.3
    eta: 0.2
    lambda_pred: 1.0
    lambda_ts: 1.0
    lambda_hz: 1.0
    lambda_cka: 1.0
    terms:
      x_contrast: true
      knn: true
      cpc: true
      proto: true
      pred: true
      ts: true
      hz: true
      cka: true
    curriculum:
      enabled: true
      schedule: cosine
      start: 0.1
      end: 1.0
      ramp: 0.5
    curriculum_terms:
    - cpc
    - proto
    - inv
    x_exclude_adjacent: false
  augment:
    view_a:
      scan_mask: 0.2
      slot_drop: 0.2
      task_noise: 0.05
      feature_dropout: 0.1
    view_b:
      scan_mask: 0.05
      slot_drop: 0.0
      task_noise: 0.01
      feature_dropout: 0.0
  grid_feature_drop:
  - 0.1
  - 0.0
  grid_noise:
  - 0.05
  - 0.01
eval_every: 50
eval_episodes: 1000
eval_greedy: false
add_rate_start: null
curriculum:
- 0.1
- 0.6
rollout_workers: 0
threads: 1
progress: false
tensorboard: true
