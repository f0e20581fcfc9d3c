# The fuser setting chosen on the validation split (README, "Fuser chosen on the val split by
# MPF's MDB over all rows": the main job's 48-setting grid, seed 42): paper update, eta 0.7,
# gamma 0.02, scale of Gamma 1 / m. The one place for it: experiment=finetune_fuser starts from
# it and experiment=compare_finetune's "before" uses it (their defaults lists merge it into
# model.fuser, after the fuser group). The update form is the fuser group's (fuser/paper.yaml:
# paper), so fuser@model.fuser=likelihood still chooses the other one; command-line overrides
# (model.fuser.eta=...) win as usual.
eta: 0.7
gamma: 0.02
performance_metric:
  scale: 1.0
