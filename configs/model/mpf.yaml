# The one LightningModule (mpf_train/module.py): the learned predictor (configs/predictor/trajectron),
# the rule-hierarchy predictor (predictor/rh), constant velocity (predictor/constant_velocity) and
# the fuser (configs/fuser/*). `experiment=train_learned` trains `learned` alone;
# `experiment=evaluate` rolls MPF over episodes and evaluates every predictor, the static mixture
# and MPF. Examples:
#   model.fuser.eta=0.4   fuser@model.fuser=likelihood   performance_metric@model.fuser.performance_metric=likelihood
#   model.fused=[learned,rh,cv]                                   (fuse three predictors)
#   model.learned=null model.fused=[rh,cv]                        (no learned predictor, no checkpoint)
#   rules@model.rh.hierarchy=no_speed_limit                       (another rule hierarchy)
defaults:
  - /predictor@learned: trajectron
  - /predictor@rh: rh
  - /predictor@cv: constant_velocity
  - /fuser@fuser: paper
  - /scheduler@scheduler: exponential   # or cosine (experiment=train_learned uses it)
  - _self_

_target_: mpf_train.module.MPFModule
_convert_: all              # plain lists / dicts (checkpoints load with weights_only=True)
fused: [learned, rh]        # MPF fuses these, in the order of the belief (b0 entries follow it)
num_samples: 20             # N
# the settings, in groups (mpf_train/module_config.py: every field's meaning there)
sampling:
  _target_: mpf_train.module_config.MPFSamplingConfig
  sample_kwargs:
    learned:
      mode: z_sample        # one z ~ p(z|x) per trajectory: i.i.d. draws of the process whose linearisation log_prob scores, jointly over the horizon (MPF takes the first N^m); full_dist: per-step mixture (Trajectron++ default)
  non_iid: resample         # samples marked not i.i.d. (mode=per_z) are resampled; or: error
  max_batch: 256            # MPF calls each predictor on at most this many samples at a time (faster on CPU)
training:
  _target_: mpf_train.module_config.MPFTrainingConfig
  train_predictor: learned  # trained by experiment=train_learned (its own loss)
  grad_clip_value: 1.0
  noise_seed: null          # null: training noise from each process's RNG; an int: drawn per global batch, so W processes train as one (docs/scale.md)
evaluation:
  _target_: mpf_train.module_config.MPFEvaluationConfig
  eval_seed: 0
  static_mixture: true      # evaluate the fused samples with the belief held at b0 too
  num_plot_scenes: 4
finetune:                   # experiment=finetune_fuser sets train_mode: fused and learned_init
  _target_: mpf_train.module_config.MPFFinetuneConfig
  train_mode: learned       # learned: the learned predictor's own loss | fused: the fused likelihood on episode windows
  learned_init: null        # checkpoint whose learned weights initialise the module (weights only)
  elbo_weight: 0.1          # fused mode: weight of the learned predictor's own loss
  train_groups: [learned, rh, fuser]
  scalar_lr: 0.01           # fused mode: learning rate of the RH and fuser scalars
  evidence_gradient: false  # fused mode: gradients into the predictions the performance metric scores (see docs/fuser.md)

optimizer:
  _target_: torch.optim.Adam
  _partial_: true
  lr: 0.001

