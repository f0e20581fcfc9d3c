"""The commands and override names quoted in README.md and docs/*.md exist.

Every ``python train.py ...``, ``make ...``, ``python -m ...``, ``python <script>.py`` and
``bash <script>.sh`` command in a code block or code span of those pages is parsed:

- config group choices (``experiment=X``, ``data=X``, ``hparams_search=X``, ``trainer=X``,
  ``logger=X``, ``group@package=X``, ``hydra/launcher=X``, ...) name a file
  ``configs/<group>/X.yaml`` (or a config an installed Hydra plugin provides), and a
  ``group@package`` names a package that exists in the composed config;
- dotted overrides (``a.b.c=value``, ``~a.b``) and, in ``python train.py`` commands, top-level
  ones (``ckpt_path=...``) name keys of the config composed with Hydra's compose API from the
  same command's group choices (its experiment, data, ...); an override outside a command is
  looked up in the default config and in each experiment's, hparams_search's, trainer's,
  data config's and the SLURM launcher's; values are not checked (``<...>`` placeholders are fine);
- ``make`` targets exist in the Makefile, ``python -m mpf_train.X`` modules and script files
  exist, and each ``--flag`` of a project script occurs in its source;
- the pages' relative links (README.md, CHANGELOG.md, docs/*.md) point to existing files and,
  where they name a ``#section`` of a Markdown file, to an existing heading.

A code block preceded by the line ``<!-- example: user paths -->`` is an example with the
user's own paths or files and is skipped.
"""
from __future__ import annotations

import functools
import importlib.util
import re
import shlex
from dataclasses import dataclass, field
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "configs"
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
LINK_PAGES = [*PAGES, ROOT / "CHANGELOG.md"]
EXAMPLE_MARK = "<!-- example: user paths -->"
# groups chosen at the top level of configs/train.yaml's defaults (``data=X``)
TOP_GROUPS = {"experiment", "hparams_search", "data", "model", "trainer", "callbacks", "logger", "paths", "debug"}
COMMAND = re.compile(r"(?:^|(?<=[\s;&|(]))(python3?\s+train\.py|python3?\s+-m\s+[\w.]+|python3?\s+[\w./-]+\.py|bash\s+[\w./-]+\.sh|make(?:\s+(?!-)[\w=./-]+)*)")
OVERRIDE = re.compile(r"^(?P<prefix>\+\+|\+|~)?(?P<key>[a-z_][\w]*(?:[./@][A-Za-z_][\w]*)*)(?:=(?P<value>.*))?$")


@dataclass
class Snippet:
    page: Path
    line: int
    text: str
    fenced: bool
    commands: list[str] = field(default_factory=list)

    def where(self) -> str:
        return f"{_rel(self.page)}:{self.line}"


def _rel(page: Path) -> str:
    return str(page.relative_to(ROOT)) if page.is_relative_to(ROOT) else str(page)


# ------------------------------------------------------------------ reading the pages
def _snippets(page: Path) -> list[Snippet]:
    """The code blocks (shell ones only; backslash continuations joined, comments dropped) and
    the inline code spans of ``page``, each with its line number."""
    text = page.read_text()
    out: list[Snippet] = []
    prose: list[str] = []
    lines = text.split("\n")
    i = 0
    while i < len(lines):
        line = lines[i]
        fence = re.match(r"^\s*```(\w*)", line)
        if not fence:
            prose.append(line)
            i += 1
            continue
        lang, start = fence.group(1), i + 1
        j = i + 1
        while j < len(lines) and not re.match(r"^\s*```\s*$", lines[j]):
            j += 1
        body = lines[i + 1:j]
        example = any(EXAMPLE_MARK in p for p in prose[-2:])
        if lang in ("", "bash", "sh", "shell", "console") and not example:
            joined = "\n".join(body).replace("\\\n", " ")
            for k, cmd in enumerate(joined.split("\n")):
                cmd = re.sub(r"(^|\s)#.*$", "", cmd).strip()
                if cmd:
                    out.append(Snippet(page, start + 1 + k, cmd, fenced=True))
        prose.extend([""] * (j - i + 1))  # keep the line numbers
        i = j + 1
    joined = "\n".join(prose)
    for m in re.finditer(r"(?<!`)`([^`]+)`(?!`)", joined):
        out.append(Snippet(page, joined.count("\n", 0, m.start()) + 1, " ".join(m.group(1).split()), fenced=False))
    for s in out:
        s.commands = [m.start() for m in COMMAND.finditer(s.text)]
    return out


def _all_snippets() -> list[Snippet]:
    return [s for page in PAGES for s in _snippets(page)]


def _commands(snippet: Snippet) -> list[list[str]]:
    """Each command of the snippet as its words (up to the next command or a shell separator)."""
    starts = snippet.commands
    cmds = []
    for a, b in zip(starts, [*starts[1:], len(snippet.text)]):
        part = re.split(r"\s(?:&&|\|\||;|\|)\s|\s#", snippet.text[a:b])[0]
        try:
            words = shlex.split(part)
        except ValueError:
            words = part.split()
        cmds.append(words)
    return cmds


def _is_placeholder(value: str | None) -> bool:
    return value is None or value == "" or "<" in value or "..." in value or value == "X"


# ------------------------------------------------------------------ the configs
@functools.lru_cache(maxsize=None)
def _compose(groups: tuple[str, ...]) -> dict | None:
    """The config composed with these group choices, as a plain (unresolved) container;
    None if Hydra cannot compose it."""
    import mpf_train  # noqa: F401  (registers the schema)
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra
    from omegaconf import OmegaConf

    GlobalHydra.instance().clear()
    try:
        with initialize_config_dir(config_dir=str(CONFIGS), version_base="1.3"):
            cfg = compose(config_name="train", overrides=[*groups, f"paths.root_dir={ROOT}"], return_hydra_config=True)
    except Exception:  # noqa: BLE001 - the caller reports the failed composition
        return None
    finally:
        GlobalHydra.instance().clear()
    return OmegaConf.to_container(cfg, resolve=False)


def _has(cfg: dict, key: str) -> bool:
    node = cfg
    for part in key.split("."):
        if not isinstance(node, dict) or part not in node:
            return False
        node = node[part]
    return True


def _fallback_contexts() -> list[tuple[str, ...]]:
    ctx = [()]
    ctx += [(f"experiment={p.stem}",) for p in sorted((CONFIGS / "experiment").glob("*.yaml"))]
    for group in ("hparams_search", "trainer", "data"):
        ctx += [(f"{group}={p.stem}",) for p in sorted((CONFIGS / group).glob("*.yaml"))]
    ctx += [("hydra/launcher=slurm",)]
    return ctx


def _group_option_exists(group: str, option: str) -> bool:
    if "*" in option:  # data=trajdata_*: one of them
        return any((CONFIGS / group).glob(f"{option}.yaml"))
    if (CONFIGS / group / f"{option}.yaml").is_file():
        return True
    # a config an installed Hydra plugin provides (hydra/launcher=submitit_local)
    return group.startswith("hydra/") and _compose((f"{group}={option}",)) is not None


@dataclass
class Override:
    prefix: str
    key: str
    value: str | None
    group: str | None = None     # a group choice: its group
    package: str | None = None   # group@package

    @property
    def alternatives(self) -> list[str]:
        # a|b: the docs' "one of"; a,b: a multirun's sweep over the options
        return [] if _is_placeholder(self.value) else [v for v in re.split(r"[|,]", self.value) if v]


def _overrides(words: list[str], *, command: bool) -> list[Override]:
    out = []
    for word in words:
        word = word.strip("'\",;[]()")
        m = OVERRIDE.match(word)
        if not m or (m.group("value") is None and m.group("prefix") != "~"):
            continue
        prefix, key, value = m.group("prefix") or "", m.group("key"), m.group("value")
        if "@" in key:
            group, package = key.split("@", 1)
            out.append(Override(prefix, key, value, group=group, package=package))
        elif "/" in key:
            out.append(Override(prefix, key, value, group=key))
        elif key in TOP_GROUPS:
            out.append(Override(prefix, key, value, group=key))
        elif "." in key or command:
            out.append(Override(prefix, key, value))
    return out


def _group_choices(overrides: list[Override]) -> tuple[str, ...]:
    """The group choices of a command that compose (placeholders and alternatives left out)."""
    return tuple(f"{o.key}={o.alternatives[0]}" for o in overrides  # a sweep composes with each: its first here
                 if o.group and (len(o.alternatives) == 1 or "," in o.value) and "*" not in o.alternatives[0])


# ------------------------------------------------------------------ the checks
def check_snippet(snippet: Snippet, makefile_targets: set[str]) -> list[str]:
    """What is wrong with the commands and overrides of one snippet (empty: nothing)."""
    where = snippet.where()
    if snippet.commands:
        return [p for words in _commands(snippet) for p in _check_command(words, where, makefile_targets)]
    # overrides outside a command (a code span such as `model.fuser.eta=0.4`)
    return _check_overrides(_overrides(snippet.text.split(), command=False), where, command=False)


def _check_command(words: list[str], where: str, makefile_targets: set[str]) -> list[str]:
    problems = []
    head = words[0]
    if head == "make":
        for target in words[1:]:
            if "=" not in target and target not in makefile_targets:
                problems.append(f"{where}: `make {target}`: no such Makefile target")
        return problems
    if head == "bash" or (head.startswith("python") and len(words) > 1 and words[1].endswith(".py") and words[1] != "train.py"):
        script = ROOT / words[1]
        if not script.is_file():
            return [f"{where}: `{' '.join(words[:2])}`: no file {words[1]}"]
        return problems + _check_flags(words[2:], script, where)
    if head.startswith("python") and words[1:2] == ["-m"]:
        module = words[2]
        if module.split(".")[0] in ("mpf_train", "models", "rules", "geometry", "benchmarks", "tests"):
            path = ROOT / Path(*module.split("."))
            source = path.with_suffix(".py") if path.with_suffix(".py").is_file() else path / "__main__.py"
            if not source.is_file():
                return [f"{where}: `python -m {module}`: no module {module} in the project"]
            return problems + _check_flags(words[3:], source, where)
        if importlib.util.find_spec(module) is None:
            problems.append(f"{where}: `python -m {module}`: not importable")
        return problems
    if head.startswith("python") and words[1:2] == ["train.py"]:
        return _check_overrides(_overrides(words[2:], command=True), where, command=True)
    return problems


def _check_flags(args: list[str], source: Path, where: str) -> list[str]:
    text = source.read_text()
    return [f"{where}: `{a}` is not an option of {source.relative_to(ROOT)}"
            for a in args if re.fullmatch(r"--[a-z][\w-]*", a.split("=")[0]) and f'"{a.split("=")[0]}"' not in text
            and f"'{a.split('=')[0]}'" not in text]


def _check_overrides(overrides: list[Override], where: str, command: bool) -> list[str]:
    problems = []
    for o in overrides:
        if o.group:
            for option in o.alternatives:
                if not _group_option_exists(o.group, option):
                    problems.append(f"{where}: `{o.key}={option}`: no configs/{o.group}/{option}.yaml")
    choices = _group_choices(overrides)
    base = _compose(choices)
    if base is None:
        return problems + [f"{where}: the group choices {list(choices)} do not compose"]
    contexts = [base] if command else [base, *(c for c in map(_compose, _fallback_contexts()) if c is not None)]
    for o in overrides:
        if o.group and not o.package:
            continue
        if o.prefix in ("+", "++"):
            continue  # adds a key
        key = o.package if o.package else o.key
        if key.startswith("hydra.sweeper.params."):
            key = key[len("hydra.sweeper.params."):]
        if not any(_has(c, key) for c in contexts):
            context = f"composed with {list(choices)}" if command else "in the default config or any experiment's"
            problems.append(f"{where}: `{o.prefix}{o.key}`: no key {key!r} {context}")
    return problems


def _makefile_targets() -> set[str]:
    return set(re.findall(r"^([\w.-]+)\s*:(?!=)", (ROOT / "Makefile").read_text(), re.M))


def _slug(heading: str) -> str:
    """GitHub's anchor of a Markdown heading."""
    text = re.sub(r"[^\w\- ]", "", heading.strip().lower())
    return text.replace(" ", "-")


def _anchors(page: Path) -> set[str]:
    anchors, counts = set(), {}
    in_code = False
    for line in page.read_text().split("\n"):
        if line.lstrip().startswith("```"):
            in_code = not in_code
        m = None if in_code else re.match(r"^#{1,6}\s+(.*?)\s*#*\s*$", line)
        if m:
            slug = _slug(m.group(1))
            n = counts.get(slug, 0)
            anchors.add(slug if n == 0 else f"{slug}-{n}")
            counts[slug] = n + 1
    return anchors


def check_links(page: Path) -> list[str]:
    problems = []
    text = re.sub(r"```.*?```", "", page.read_text(), flags=re.S)
    text = re.sub(r"`[^`]*`", "", text)
    for m in re.finditer(r"\]\(([^)\s]+)\)", text):
        target = m.group(1)
        if re.match(r"^[a-z]+:", target):
            continue  # https:, mailto:
        path, _, anchor = target.partition("#")
        file = (page.parent / path).resolve() if path else page
        line = text.count("\n", 0, m.start()) + 1
        if not file.exists():
            problems.append(f"{_rel(page)}:~{line}: link to {target}: no such file")
        elif anchor and file.suffix == ".md" and anchor not in _anchors(file):
            problems.append(f"{_rel(page)}:~{line}: link to {target}: no heading '#{anchor}' in {file.name}")
    return problems


# ------------------------------------------------------------------ the tests
def test_the_pages_quote_commands():
    """The parser finds the commands (a parser that finds none would pass every check)."""
    snippets = _all_snippets()
    commands = [w for s in snippets for w in _commands(s)]
    heads = {tuple(w[:2]) for w in commands}
    assert ("make", "run") in heads and ("make", "test") in heads
    assert sum(w[:2] == ["python", "train.py"] for w in commands) >= 10
    assert any(w[:3] == ["python", "-m", "mpf_train.readme_results"] for w in commands)
    assert any(w[:2] == ["python", "benchmarks/bench_mpf.py"] for w in commands)


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_commands_and_overrides_exist(page):
    targets = _makefile_targets()
    problems = [p for s in _snippets(page) for p in check_snippet(s, targets)]
    assert not problems, "\n".join(problems)


@pytest.mark.parametrize("page", LINK_PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_relative_links_point_to_existing_files_and_headings(page):
    problems = check_links(page)
    assert not problems, "\n".join(problems)


def test_a_renamed_key_group_option_target_or_module_fails(tmp_path):
    """The checks fail for what no longer exists (each a name the pages quote, renamed)."""
    targets = _makefile_targets()
    page = tmp_path / "page.md"

    def problems(text: str) -> list[str]:
        page.write_text(text)
        return [p for s in _snippets(page) for p in check_snippet(s, targets)]

    assert not problems("`python train.py experiment=finetune_fuser model.finetune.learned_init=<ckpt> model.finetune.scalar_lr=0.1`")
    assert problems("`python train.py experiment=finetune_fuser model.finetune.learned_init=<ckpt> model.finetune.scalar_lrate=0.1`")
    assert not problems("`model.fuser.performance_metric.scale=4`") and problems("`model.fuser.performance_metric.scal=4`")
    assert not problems("`model.scheduler.T_max=2000`")  # exists with experiment=train_learned's cosine
    assert problems("`python train.py experiment=evaluate model.scheduler.T_max=2000`")  # not with evaluate's
    assert problems("`python train.py experiment=evaluat`") and problems("`fuser@model.fuser=likelihod`")
    assert problems("`python train.py trainer=gpu|ddp|dp`") and problems("`rules@model.rh.hierarch=default`")
    assert problems("```bash\nmake tests\n```") and not problems("```bash\nmake test-other-cpu\n```")
    assert problems("`python -m mpf_train.readme_result <run>`") and problems("`python benchmarks/bench_mpff.py`")
    assert problems("`python -m mpf_train.rh_calibrate --store x --density-sigmas`")
    assert problems("```bash\npython train.py experiment=evaluate hparams_search=eta_sweep \\\n    evaluation.num_bootsrap=10\n```")
    assert not problems(f"{EXAMPLE_MARK}\n```bash\npython train.py data=my_own\n```")
    assert not problems("`python train.py experiment=evaluate 'hydra.sweeper.params.model.rh.boltzmann.temperature=interval(0.1, 3.0)'`")
    assert problems("`python train.py experiment=evaluate 'hydra.sweeper.params.model.rh.boltzmann.temprature=interval(0.1, 3.0)'`")
    page.write_text("[a](missing.md) [b](#nowhere)\n\n# Here\n\n[c](#here)")
    assert len(check_links(page)) == 2
