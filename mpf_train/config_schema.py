"""The schema of the config tree: an unknown key in any config file is an error naming the key.

Two parts, because the tree holds two kinds of nodes:

1. **The keys the run code reads itself** (the top level of ``configs/train.yaml`` and the keys
   experiments add there, ``evaluation``, ``fuser_selection``, ``paths``) are dataclasses
   registered with Hydra's ConfigStore as ``train_schema``, the first entry of
   ``configs/train.yaml``'s defaults list. Hydra merges every file of the composition into it,
   so a misspelt key in ``train.yaml``, an experiment, an ``hparams_search`` or a ``debug`` file
   fails composition with the file and the full key named, e.g. ``In 'experiment/evaluate':
   ConfigKeyError ... Key 'num_bootsrap' not in 'EvaluationConfig' full_key:
   evaluation.num_bootsrap``. The types are checked there too (``seed=fast`` fails).

2. **The nodes Hydra instantiates** (every mapping with a ``_target_``: ``data`` and its
   ``source``, ``model`` with its predictors, fuser, performance metric, optimiser and scheduler,
   ``trainer``, each callback and logger) are checked after composition by
   :func:`validate_config` against the signature of the class or function their ``_target_``
   names (``inspect.signature``; a dataclass target, such as the learned predictor's setting
   groups ``model.learned.decoder`` of :mod:`models.trajectron_config` or the RH predictor's
   ``model.rh.boltzmann`` of :mod:`models.rh_config`, against its fields).
   The signature is what instantiation accepts, so it cannot disagree with the code. A target
   whose class lists former argument names in ``MOVED_KEYS`` (``Trajectron``, ``RHPredictor``,
   ``MPFModule``, ``MPFDataModule``) has such a key named with its new place
   (``'model.learned.dec_hidden' moved to 'model.learned.decoder.hidden'``,
   ``'model.rh.temperature' moved to 'model.rh.boltzmann.temperature'``). A target that
   accepts ``**kwargs`` is exempt;
   Hydra's own keys (``_target_``, ``_partial_``, ``_convert_``, ``_recursive_``, ``_args_``)
   are allowed everywhere. Plain mappings passed whole to a constructor are checked where
   their keys are known (:data:`NESTED`: ``data.store`` against ``StoreParams``, ``data.sample``
   against ``SampleParams``, ``model.rh.hierarchy`` against ``RuleHierarchy`` and each of its
   rules against that rule's class); the other plain mappings (e.g. ``data.source.splits``,
   ``model.sampling.sample_kwargs``) have free keys and are not checked. The ``hydra`` node is Hydra's
   (its own schema and its plugins' validate it). :func:`validate_config` checks the keys of
   part 1 against the dataclasses as well (a key added with ``+key=...`` on the command line).

Errors read ``config: unknown key 'model.fuser.etaa' (did you mean 'eta'?) ...`` with
suggestions from :mod:`difflib`. :func:`mpf_train.entry.run` calls :func:`validate_config` first,
before the value checks (:mod:`mpf_train.config_check`) and before any data is built; a
multirun calls ``run`` once per job, on that job's composed config.

Importing :mod:`mpf_train` registers the schema, which composing ``configs/train.yaml`` needs
(``train.py`` does; so does anything that imports a module of this package).
"""
import dataclasses
import difflib
import inspect
from dataclasses import dataclass, field
from typing import Any, Callable, Dict, List, Optional

from hydra.core.config_store import ConfigStore
from omegaconf import MISSING, DictConfig, OmegaConf

HYDRA_KEYS = frozenset({"_target_", "_partial_", "_convert_", "_recursive_", "_args_"})


# ------------------------------------------------------------------ part 1: the run's own keys
# MISSING: the value comes from configs/train.yaml (the one place for it); None: a key only some
# experiments set.

@dataclass
class EvaluationConfig:
    cvar_alpha: float = MISSING
    num_bootstrap: int = MISSING
    prediction_cache: Optional[str] = MISSING
    figures: bool = MISSING


@dataclass
class FuserGridConfig:
    update: List[str] = MISSING
    eta: List[float] = MISSING
    gamma: List[float] = MISSING
    scale: List[float] = MISSING


@dataclass
class FuserSelectionConfig:
    split: str = MISSING
    grid: FuserGridConfig = field(default_factory=FuserGridConfig)


@dataclass
class ShiftCheckConfig:
    stat: str = MISSING
    per: Optional[str] = None
    relative: bool = False
    min: Optional[float] = None
    max: Optional[float] = None


@dataclass
class ShiftSpecConfig:
    description: str = ""
    data: Optional[str] = None
    overrides: List[str] = field(default_factory=list)
    split: Optional[str] = None
    checks: List[ShiftCheckConfig] = field(default_factory=list)


@dataclass
class ShiftConfig:
    split: str = MISSING
    reference: Optional[str] = MISSING
    limit_eval_episodes: Optional[int] = MISSING
    figures_per_shift: bool = MISSING
    strict: bool = MISSING
    select_fuser: bool = MISSING
    shifts: Dict[str, ShiftSpecConfig] = field(default_factory=dict)


@dataclass
class PathsConfig:
    root_dir: str = MISSING
    data_dir: str = MISSING
    log_dir: str = MISSING
    output_dir: str = MISSING


@dataclass
class TrainConfig:
    task: str = MISSING
    task_name: str = MISSING
    seed: int = MISSING
    train: bool = MISSING
    test: bool = MISSING
    ckpt_path: Optional[str] = MISSING
    num_scene_plots: int = MISSING
    eval_split: str = MISSING
    load_scope: str = MISSING
    optimized_metric: Optional[str] = MISSING
    tune_malloc: bool = MISSING
    evaluation: EvaluationConfig = field(default_factory=EvaluationConfig)
    paths: PathsConfig = field(default_factory=PathsConfig)
    # experiment=pipeline
    fuser_selection: Optional[FuserSelectionConfig] = None
    # experiment=shift_suite (configs/shift/)
    shift: Optional[ShiftConfig] = None
    # experiment=compare_finetune
    before_ckpt: Optional[str] = None
    after_ckpt: Optional[str] = None
    # instantiated groups: their keys are checked against their targets (validate_config)
    data: Any = MISSING
    model: Any = MISSING
    trainer: Any = MISSING
    callbacks: Any = MISSING
    logger: Any = MISSING


SCHEMA_NAME = "train_schema"


def register() -> None:
    """Store :class:`TrainConfig` as ``train_schema`` (idempotent)."""
    ConfigStore.instance().store(name=SCHEMA_NAME, node=TrainConfig)


# ------------------------------------------------------------------ part 2: instantiated nodes
def _hierarchy_rules(rules: Any, path: str, errors: list[str]) -> None:
    """Each rule of a hierarchy: ``name`` (from ``rules.traffic.RULES``), then that rule's
    constructor arguments (or ``params: {...}``)."""
    from rules.traffic import RULES

    if not isinstance(rules, list):
        return
    for i, entry in enumerate(rules):
        if not isinstance(entry, dict) or entry.get("name") not in RULES:
            continue  # the hierarchy's own check names an unknown rule
        cls = RULES[entry["name"]]
        _check_keys({k: v for k, v in entry.items() if k not in ("name", "params")}, cls, f"{path}[{i}]",
                    f"not an argument of rule {entry['name']!r} ({_qualname(cls)})", errors)
        if isinstance(entry.get("params"), dict):
            _check_keys(entry["params"], cls, f"{path}[{i}].params",
                        f"not an argument of rule {entry['name']!r} ({_qualname(cls)})", errors)


def _store_params():
    from mpf_train.data.store import StoreParams
    return StoreParams


def _sample_params():
    from mpf_train.data.samples import SampleParams
    return SampleParams


def _split_names():
    from mpf_train.data.datamodule_config import DataSplitNamesConfig
    return DataSplitNamesConfig


def _rule_hierarchy():
    from rules.hierarchy import RuleHierarchy
    return RuleHierarchy


# (target, argument) -> what the plain mapping passed as that argument is unpacked into, and a
# check of its entries' own nested values (or None)
NESTED: dict[tuple[str, str], tuple[Callable[[], Callable], Optional[Callable]]] = {
    ("mpf_train.data.datamodule.MPFDataModule", "store"): (_store_params, None),
    ("mpf_train.data.datamodule.MPFDataModule", "sample"): (_sample_params, None),
    ("mpf_train.data.datamodule.MPFDataModule", "split_names"): (_split_names, None),  # +data.split_names.* (no _target_)
    ("models.rh_predictor.RHPredictor", "hierarchy"): (_rule_hierarchy, {"rules": _hierarchy_rules}),
}


def _qualname(obj: Any) -> str:
    return f"{getattr(obj, '__module__', '?')}.{getattr(obj, '__qualname__', repr(obj))}"


def _accepted(obj: Callable) -> Optional[set[str]]:
    """The keyword names ``obj`` accepts, or None when it takes ``**kwargs`` (anything)."""
    if dataclasses.is_dataclass(obj):
        return {f.name for f in dataclasses.fields(obj) if f.init}
    try:
        sig = inspect.signature(obj)
    except (TypeError, ValueError):
        return None  # no signature to check against
    params = sig.parameters.values()
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params):
        return None
    return {p.name for p in params if p.kind in (inspect.Parameter.POSITIONAL_OR_KEYWORD, inspect.Parameter.KEYWORD_ONLY)}


def _unknown(key: str, path: str, allowed: set[str], where: str, moved: Optional[dict] = None) -> str:
    full = f"{path}.{key}" if path else key
    if moved and key in moved:  # a former name: where it went
        new = f"{path}.{moved[key]}" if path else moved[key]
        return f"unknown key {full!r}: {key!r} moved to {new!r} ({where})"
    close = difflib.get_close_matches(key, sorted(allowed), n=3, cutoff=0.6)
    hint = f" (did you mean {' or '.join(repr(c) for c in close)}?)" if close else ""
    return f"unknown key {full!r}{hint}: {where}"


def _check_keys(node: dict, obj: Callable, path: str, where: str, errors: list[str]) -> Optional[set[str]]:
    """Append an error for each key of ``node`` that ``obj`` does not accept; a target whose
    ``MOVED_KEYS`` (former name -> its new key under the node, e.g. ``Trajectron``'s
    ``dec_hidden`` -> ``decoder.hidden``) lists the key is named with its new place."""
    allowed = _accepted(obj)
    if allowed is None:
        return None
    moved = getattr(obj, "MOVED_KEYS", None)
    for key in node:
        if key not in allowed and key not in HYDRA_KEYS:
            errors.append(_unknown(str(key), path, allowed, where, moved if isinstance(moved, dict) else None))
    return allowed


def _walk(value: Any, path: str, errors: list[str]) -> None:
    """Check every ``_target_`` mapping under ``value`` (plain containers, unresolved)."""
    if isinstance(value, list):
        for i, item in enumerate(value):
            _walk(item, f"{path}[{i}]", errors)
        return
    if not isinstance(value, dict):
        return
    target = value.get("_target_")
    if not isinstance(target, str) or "${" in target:
        for key, item in value.items():
            _walk(item, f"{path}.{key}" if path else str(key), errors)
        return
    from hydra.utils import get_object

    try:
        obj = get_object(target)
    except Exception:  # noqa: BLE001  (instantiation reports a target that does not import)
        obj = None
    allowed = _check_keys(value, obj, path, f"not an argument of {_qualname(obj)}", errors) if obj is not None else None
    for key, item in value.items():
        if key in HYDRA_KEYS or (allowed is not None and key not in allowed):
            continue
        sub = f"{path}.{key}" if path else str(key)
        nested = NESTED.get((target, str(key)))
        if nested is not None and isinstance(item, dict) and "_target_" not in item:
            make, deeper = nested
            cls = make()
            _check_keys(item, cls, sub, f"not an argument of {_qualname(cls)}", errors)
            for dkey, check in (deeper or {}).items():
                if dkey in item:
                    check(item[dkey], f"{sub}.{dkey}", errors)
            continue
        _walk(item, sub, errors)


def _check_schema(node: Any, schema: type, path: str, errors: list[str]) -> None:
    """The keys of ``node`` against the dataclass ``schema`` (recursively where a field is one)."""
    if not isinstance(node, dict):
        return
    fields = {f.name: f for f in dataclasses.fields(schema)}
    for key, item in node.items():
        if key == "hydra" and not path:
            continue
        if key not in fields:
            errors.append(_unknown(str(key), path, set(fields), f"not a key of {schema.__name__} (mpf_train/config_schema.py)"))
            continue
        _check_field(item, fields[key].type, f"{path}.{key}" if path else str(key), errors)


def _check_field(item: Any, ftype: Any, path: str, errors: list[str]) -> None:
    """A field's value against its type: a dataclass (its keys), or a ``Dict[str, dataclass]`` /
    ``List[dataclass]`` (each value's keys: ``shift.shifts.<name>``, its ``checks[i]``)."""
    import typing

    args = [a for a in typing.get_args(ftype) if a is not type(None)]
    origin = typing.get_origin(ftype)
    if origin is typing.Union and len(args) == 1:  # Optional[X]
        ftype, origin, args = args[0], typing.get_origin(args[0]), list(typing.get_args(args[0]))
    if origin is dict and len(args) == 2 and dataclasses.is_dataclass(args[1]) and isinstance(item, dict):
        for k, v in item.items():
            _check_schema(v, args[1], f"{path}.{k}", errors)
    elif origin is list and args and dataclasses.is_dataclass(args[0]) and isinstance(item, list):
        for i, v in enumerate(item):
            _check_schema(v, args[0], f"{path}[{i}]", errors)
    elif (inner := _dataclass_of(ftype)) is not None:
        _check_schema(item, inner, path, errors)


def _dataclass_of(ftype: Any) -> Optional[type]:
    if dataclasses.is_dataclass(ftype):
        return ftype
    return next((a for a in getattr(ftype, "__args__", ()) or () if dataclasses.is_dataclass(a)), None)  # Optional[...]


GLOBAL_GROUPS = ("experiment", "hparams_search", "debug")  # files in the global package: they may set any key


def _choices(cfg: DictConfig) -> dict:
    try:
        from hydra.core.hydra_config import HydraConfig

        if HydraConfig.initialized():
            return dict(HydraConfig.get().runtime.choices)
    except Exception:  # noqa: BLE001  (no Hydra run: the composed hydra node, if any)
        pass
    return dict(OmegaConf.select(cfg, "hydra.runtime.choices", default=None) or {})


def _where(full_key: str, choices: dict) -> str:
    """`` [group fuser@model.fuser=paper; experiment=evaluate]``: the chosen config group whose
    package holds ``full_key`` and the chosen global files, which may have written it too."""
    packages = {}
    for name, choice in choices.items():
        group, _, package = str(name).partition("@")
        if choice is not None and not group.startswith("hydra") and group not in GLOBAL_GROUPS:
            packages[package or group.replace("/", ".")] = f"{name}={choice}"
    key = full_key.split("[")[0]
    best = max((p for p in packages if key == p or key.startswith(p + ".")), key=len, default=None)
    parts = ([f"group {packages[best]}"] if best else []) + [f"{g}={choices[g]}" for g in GLOBAL_GROUPS if choices.get(g)]
    return f" [{'; '.join(parts)}]" if parts else ""


def validate_config(cfg: DictConfig) -> None:
    """Raise ``ValueError`` naming every unknown key of ``cfg``: the run's own keys against
    :class:`TrainConfig`, every ``_target_`` node against its target's signature (and the
    plain mappings of :data:`NESTED`). Changes nothing; reads no file."""
    tree = OmegaConf.to_container(cfg, resolve=False, throw_on_missing=False)
    tree.pop("hydra", None)
    errors: list[str] = []
    _check_schema(tree, TrainConfig, "", errors)
    _walk(tree, "", errors)
    if errors:
        choices = _choices(cfg)
        lines = [e + _where(e.split("'")[1], choices) for e in errors]
        raise ValueError("config: " + "\nconfig: ".join(lines))


__all__ = ["NESTED", "TrainConfig", "EvaluationConfig", "FuserSelectionConfig", "PathsConfig", "register", "validate_config"]
