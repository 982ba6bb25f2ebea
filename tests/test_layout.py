"""The house's rules, checked on the source: the configs load without the training stack, each
name is defined once, pyproject declares every package the code imports, and every function
is short and keeps its state in sight."""

from __future__ import annotations

import ast
import importlib
import importlib.metadata
import re
import subprocess
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("ccrig_data", "ccrig_train", "cli")
MAX_FUNCTION_LINES = 80  # from `def` to the last line, docstring included (decorators aside)


def _sources() -> list[Path]:
    return sorted(p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py"))


def _heavy_imports(code: str) -> tuple[set[str], list[str]]:
    """The modules `python -c code` imports, and those of them from torch, lerobot or numpy."""
    result = subprocess.run(
        [sys.executable, "-X", "importtime", "-c", code],
        capture_output=True,
        text=True,
        cwd=ROOT,
        check=True,
    )
    # -X importtime writes "import time: self | cumulative | <indent>module" per import
    modules = {
        line.rsplit("|", 1)[1].strip()
        for line in result.stderr.splitlines()
        if line.startswith("import time:") and "|" in line
    }
    return modules, sorted(m for m in modules if m.split(".")[0] in ("torch", "lerobot", "numpy"))


def test_the_configs_load_and_validate_without_torch_or_lerobot():
    """Importing ccrig_train.configs and validating each config loads no torch, lerobot, numpy."""
    code = (
        "import ccrig_train.configs as c\n"
        "c.VAETrainConfig(z_dim=6, context_dim=4, lr=1e-3, weight_decay=0.0).validate()\n"
        "c.TD3Config().validate(); c.RelabelConfig().validate()\n"
        "c.OfflineRLConfig(dataset='d', out='o', method='oracle').validate()\n"
        "c.FinetuneConfig(run='r', dataset='d', env='nav2d', out='o').validate()\n"
        "c.EvalConfig(run='r', env='nav2d').validate()\n"
        "c.ReproduceConfig().validate(); c.CollectConfig().validate()\n"
    )
    modules, heavy = _heavy_imports(code)
    assert "ccrig_train.configs" in modules
    assert not heavy, f"importing/validating the configs loaded {heavy[:5]}"


def test_a_reproduce_worker_process_starts_without_torch_or_lerobot():
    """A pool worker of `reproduce --jobs N` unpickles its task runner from ccrig_train.jobs:
    importing it must not cost a worker torch's and lerobot's ~5 s of CPU before its stages."""
    modules, heavy = _heavy_imports("import ccrig_train.jobs")
    assert "ccrig_train.jobs" in modules
    assert not heavy, f"importing ccrig_train.jobs loaded {heavy[:5]}"


def test_no_function_is_longer_than_80_lines_or_uses_nonlocal():
    """A reader takes a function in at once: none of ccrig_data, ccrig_train and cli is over
    `MAX_FUNCTION_LINES` lines, and none rebinds an enclosing function's variable (`nonlocal`:
    closures sharing mutable state, which a class would name instead)."""
    long, nonlocal_ = [], []
    for path in _sources():
        where = path.relative_to(ROOT)
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                lines = node.end_lineno - node.lineno + 1
                if lines > MAX_FUNCTION_LINES:
                    long.append(f"{where}:{node.lineno} {node.name} ({lines} lines)")
            if isinstance(node, ast.Nonlocal):
                nonlocal_.append(f"{where}:{node.lineno} nonlocal {', '.join(node.names)}")
    assert not long, f"functions over {MAX_FUNCTION_LINES} lines: {long}"
    assert not nonlocal_, f"nonlocal state: {nonlocal_}"


def test_configs_are_imported_from_the_configs_module():
    """Every config class is imported from ccrig_train.configs (CollectConfig: also from
    ccrig_data.config, its home), never through a stage module that happens to import it."""
    from ccrig_train import configs

    names = {n for n in dir(configs) if n.endswith("Config") or n == "Scale"}
    homes = {"ccrig_train.configs", "ccrig_data.config"}
    wrong = []
    for path in sorted(
        [*_sources(), *(ROOT / "tests").glob("*.py"), *(ROOT / "bench").glob("*.py")]
    ):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.ImportFrom) and node.module and node.module not in homes:
                if node.module.startswith(("ccrig_train", "ccrig_data")):
                    bad = [a.name for a in node.names if a.name in names]
                    if bad:
                        where = path.relative_to(ROOT)
                        wrong.append(f"{where}:{node.lineno} {bad} from {node.module}")
    assert not wrong, f"configs imported through other modules: {wrong}"


def test_methods_are_defined_once():
    """One METHODS tuple (ccrig_train/configs.py): no other module assigns it or spells the
    method names out as a tuple or list of their own."""
    from typing import get_args

    from ccrig_train import configs

    names = set(configs.METHODS)
    assert configs.METHODS == get_args(configs.Method) == ("ccrig", "rig", "oracle")
    for path in _sources():
        tree = ast.parse(path.read_text(), str(path))
        for node in ast.walk(tree):
            if isinstance(node, ast.Assign | ast.AnnAssign):
                targets = node.targets if isinstance(node, ast.Assign) else [node.target]
                for target in targets:
                    if isinstance(target, ast.Name) and target.id == "METHODS":
                        assert path.name == "configs.py", f"{path}:{node.lineno} defines METHODS"
            if isinstance(node, ast.Tuple | ast.List) and path.name != "configs.py":
                values = {e.value for e in node.elts if isinstance(e, ast.Constant)}
                assert values != names, f"{path}:{node.lineno} spells out the methods"
    # every module that has a METHODS has the same object
    for path in _sources():
        name = ".".join(path.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__")
        if "METHODS" in path.read_text():
            module = importlib.import_module(name)
            if hasattr(module, "METHODS"):
                assert module.METHODS is configs.METHODS, name


def test_env_defaults_are_stated_once_in_the_env_specs():
    """What ccrig assumes about an env is its `EnvSpec` (ccrig_data/envs/): no other module
    compares a name with a built-in env's or keys a table by them, but the specs' registration
    (envs/__init__.py) and reproduce's per-env profiles (`SCALES`, configs.py)."""
    envs = {"pusher", "nav2d"}
    allowed = {ROOT / "ccrig_data/envs/__init__.py", ROOT / "ccrig_train/configs.py"}
    for path in _sources():
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Compare):
                sides = [node.left, *node.comparators]
                named = {s.value for s in sides if isinstance(s, ast.Constant)}
                assert not named & envs, f"{path}:{node.lineno} compares with an env's name"
            if isinstance(node, ast.Dict) and path not in allowed:
                keys = {k.value for k in node.keys if isinstance(k, ast.Constant)}
                assert not keys & envs, f"{path}:{node.lineno} keys a table by env names"


def _imports() -> dict[str, bool]:
    """Third-party top-level name -> whether some import of it runs at module import (False:
    every import of it sits inside a function, run only when that function is)."""
    ours = set(PACKAGES)
    found: dict[str, bool] = {}

    def visit(node: ast.AST, in_function: bool) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.Import):
                names = [a.name for a in child.names]
            elif isinstance(child, ast.ImportFrom) and child.level == 0 and child.module:
                names = [child.module]
            else:
                names = []
            for name in names:
                top = name.split(".")[0]
                if top not in sys.stdlib_module_names and top not in ours:
                    found[top] = found.get(top, False) or not in_function
            inner = in_function or isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef)
            visit(child, inner)

    for path in _sources():
        visit(ast.parse(path.read_text(), str(path)), False)
    return found


def _names(requirements: list[str]) -> set[str]:
    """PEP 503 names of requirement strings (`lerobot[dataset]==0.6.1` -> `lerobot`)."""
    return {
        re.sub(r"[-_.]+", "-", re.match(r"[A-Za-z0-9._-]+", r).group()).lower()
        for r in requirements
    }


def test_pyproject_declares_every_package_the_code_imports():
    """Each third-party import of ccrig_data, ccrig_train and cli comes from a distribution that
    pyproject declares: in `dependencies` when imported at module level or by the core, or in an
    optional extra (not `test`) when only imported lazily for that extra."""
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    core = _names(project["dependencies"])
    extras = {
        extra: _names(reqs)
        for extra, reqs in project["optional-dependencies"].items()
        if extra != "test"
    }
    optional = set().union(*extras.values())
    distributions = importlib.metadata.packages_distributions()
    missing = []
    for top, at_module_level in sorted(_imports().items()):
        assert top in distributions, f"`import {top}`: no installed distribution provides it"
        dists = _names(distributions[top])
        allowed = core if at_module_level else core | optional
        if not dists & allowed:
            missing.append(f"{top} ({', '.join(sorted(dists))})")
    assert not missing, f"imported but not declared in pyproject.toml: {missing}"


def test_readme_counts_the_slow_tests_and_names_the_functions_it_wraps():
    """README's Tests section: the number of `slow` tests, and each of our functions that a test
    replaces exists (a renamed one would leave the README's list stale)."""
    readme = (ROOT / "README.md").read_text()
    slow = 0
    for path in sorted((ROOT / "tests").glob("test_*.py")):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.FunctionDef):
                slow += sum(ast.unparse(d) == "pytest.mark.slow" for d in node.decorator_list)
    assert f"skips the {slow} marked `slow`" in readme
    from ccrig_data import frames, lerobot_compat
    from ccrig_data.dataset import Dataset
    from ccrig_data.storage import backends
    from ccrig_train import rollouts, vae_train

    for owner, name in (
        (vae_train, "vae_loss"),
        (frames, "_write_all"),
        (frames, "_decode_image_feature"),
        (frames, "CHUNK"),
        (backends.S3Store, "put_files"),
        (rollouts, "make_env"),
        (Dataset, "open"),
        (lerobot_compat, "SPEEDUPS_VERIFIED_FOR"),
    ):
        assert hasattr(owner, name) and f"{name}`" in readme, name
