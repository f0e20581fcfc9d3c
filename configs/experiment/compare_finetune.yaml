# @package _global_
# MPF before and after fine-tuning through the fuser, on the same scenes, side by side:
#   python train.py experiment=compare_finetune before_ckpt=<train_learned last.ckpt> \
#       after_ckpt=<finetune_fuser last.ckpt> eval_split=val
# "before" takes the learned weights of before_ckpt and the RH predictor and fuser of this
# config (the same starting point as experiment=finetune_fuser: the fuser setting chosen on val,
# configs/fuser_setting/chosen.yaml); "after" takes every predictor
# and the fuser from after_ckpt. Writes before/ and after/ (as experiment=evaluate) and
# comparison.md / comparison.json; choose on eval_split=val, the test split once at the end.
defaults:
  - /fuser_setting@model.fuser: chosen
  - _self_

task: compare_finetune
eval_split: val
before_ckpt: ???
after_ckpt: ???
