"""The layout's one import direction: sim -> models -> estimation -> control | learning -> viz -> experiments -> cli.

Every import in `tnctl/` (at module level or inside a function) must point to a lower layer
or stay inside its own package, and the module import graph has no cycle (docs/architecture.md).
"""

import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
#: Layers, lowest first; packages of one layer do not import each other.
LAYERS = (("tnctl.sim", "tnctl"), ("tnctl.models",), ("tnctl.estimation",), ("tnctl.control", "tnctl.learning"), ("tnctl.viz",),
          ("tnctl.experiments",), ("tnctl.cli",), ("tnctl.__main__",))  # fmt: skip


def package_of(module: str) -> str:
    """The layer package a module belongs to (`tnctl.control.mpc` -> `tnctl.control`; `tnctl` itself -> `tnctl`)."""
    for package in sorted((p for layer in LAYERS for p in layer), key=len, reverse=True):
        if module == package or module.startswith(package + "."):
            return package
    raise AssertionError(f"{module} is in no layer")


def rank(package: str) -> int:
    return next(i for i, layer in enumerate(LAYERS) if package in layer)


def modules() -> dict[str, Path]:
    out = {}
    for path in (ROOT / "tnctl").rglob("*.py"):
        parts = list(path.relative_to(ROOT).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts.pop()
        out[".".join(parts)] = path
    return out


def imports(path: Path, module: str, known: set[str]) -> set[str]:
    """The project modules `path` imports (relative imports resolved; `from pkg import mod` counts `pkg.mod`)."""
    out = set()
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(package.split(".")[: len(package.split(".")) - node.level + 1] + ([base] if base else []))
            names = [base] + [f"{base}.{a.name}" for a in node.names]
        else:
            continue
        for name in names:
            while name and name not in known:
                name = name.rpartition(".")[0]
            if name and name != module:
                out.add(name)
    return out


def graph() -> dict[str, set[str]]:
    mods = modules()
    return {m: imports(p, m, set(mods)) for m, p in mods.items()}


def test_every_import_points_down_the_layers():
    bad = []
    for module, deps in graph().items():
        if module == "tnctl":  # the public facade (`tnctl/__init__.py`): it names every layer, imported on first use
            continue
        own = package_of(module)
        for dep in deps:
            theirs = package_of(dep)
            if theirs != own and not rank(theirs) < rank(own) and theirs != "tnctl":
                bad.append(f"{module} imports {dep}")
    assert not bad, "imports against the layer direction:\n" + "\n".join(sorted(bad))


def test_no_import_cycles():
    g = graph()
    state: dict[str, int] = {}
    cycles = []

    def visit(node: str, path: list[str]) -> None:
        state[node] = 1
        for dep in sorted(g[node]):
            if dep.startswith(node + ".") or node.startswith(dep + "."):
                continue  # a package and its own modules (re-exports)
            if state.get(dep) == 1:
                cycles.append(" -> ".join([*path[path.index(dep) :], dep]) if dep in path else f"{node} -> {dep}")
            elif dep not in state:
                visit(dep, [*path, dep])
        state[node] = 2

    for node in sorted(g):
        if node not in state:
            visit(node, [node])
    assert not cycles, "import cycles:\n" + "\n".join(cycles)


def test_nothing_below_the_cli_imports_it():
    users = sorted(
        m
        for m, deps in graph().items()
        if package_of(m) not in ("tnctl.cli", "tnctl.__main__") and any(d.startswith("tnctl.cli") for d in deps)
    )
    assert not users, users


def test_every_experiment_records_a_command_that_gives_its_settings(tmp_path):
    """`tnctl experiment paper|demo` run library functions; each records the command line that reproduces it."""
    from tnctl.cli import build_parser, collect, control, estimate, evaluate
    from tnctl.cli.argv import experiment_argv
    from tnctl.experiments.paper import DatasetRun, demo_experiments, experiments

    parse = {"collect": collect.config_from_args, "control": control.settings_from_args, "estimate": estimate.settings_from_args}
    parse["evaluate"] = evaluate.settings_from_args
    checked = 0
    for exp in [*experiments(quick=False), *experiments(quick=True, seed=3), *demo_experiments()]:
        argv = experiment_argv(exp, tmp_path / exp.name, tmp_path / "dataset")
        args = build_parser(argv[0]).parse_args(argv)
        got = parse[argv[0]](args)
        want = exp.settings.config if isinstance(exp.settings, DatasetRun) else exp.settings
        if argv[0] == "evaluate":
            got = type(got)(**{**got.__dict__, "data": want.data})  # the folder is the run's own
        if argv[0] == "collect":
            assert args.seed == exp.settings.seed
        assert got == want, (exp.name, argv)
        checked += 1
    assert checked == 2 * 13 + 3  # the paper twice, the demo's three


def test_no_option_is_named_below_the_cli():
    """An error raised below `tnctl/cli/` names the settings field (`MPCConfig.horizon`, `overwrite=True`), which the
    command maps to its option (`tnctl.cli.options.name_fields`): a Python user never reads a flag they did not type."""
    flag = re.compile(r"(?<![\w-])--[a-z][a-z0-9-]+")
    raisers = {"ConfigError", "ValueError", "TypeError", "no_shipped_model", "warn", "warning"}
    found = []
    for module, path in modules().items():
        if package_of(module) in ("tnctl.cli", "tnctl.__main__"):
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            called = isinstance(node, ast.Call) and getattr(node.func, "id", getattr(node.func, "attr", None)) in raisers
            if isinstance(node, ast.Raise) or called:
                texts = (s.value for s in ast.walk(node) if isinstance(s, ast.Constant) and isinstance(s.value, str))
                found += [f"{module}:{node.lineno}: {m}" for t in texts for m in flag.findall(t)]
    assert not found, sorted(set(found))
