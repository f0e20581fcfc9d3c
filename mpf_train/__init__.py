"""The training / evaluation framework: data sources, store, DataModule, LightningModules.

Importing the package registers the ``${mpf_cwd:}`` config resolver (the absolute working
directory at resolution time), which ``configs/paths/default.yaml`` uses as the default
project root: unlike ``${hydra:runtime.cwd}`` it resolves before Hydra's config is set, which a
multirun's sweep directory (``hydra.sweep.dir`` under ``paths.log_dir``) needs. It also
registers the config schema (``train_schema`` in Hydra's ConfigStore, the first entry of
``configs/train.yaml``'s defaults: :mod:`mpf_train.config_schema`), which composing that config
needs.
"""
import os

from omegaconf import OmegaConf

from mpf_train.config_schema import register as _register_schema

OmegaConf.register_new_resolver("mpf_cwd", os.getcwd, replace=True)
_register_schema()
