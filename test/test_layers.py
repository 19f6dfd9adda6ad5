"""The layers: the core imports nothing above it, and no module imports itself round a cycle.

Layers, bottom up (doc/architecture.md):

* core: :mod:`falm_monitor.core` with ``estimator``, ``measure``, ``config``,
  ``adapters``, ``interfaces``, ``errors``; ROS-free, imports only the core;
* io: :mod:`falm_monitor.io` (logs in, result files out); imports the core and io;
* ros: :mod:`falm_monitor.ros` (the node); imports the core and ros;
* commands: everything else (``cli``, ``replay``, ``demo``, ``report``, ``sim``,
  ``fleet``, ``campaign``, ``validation``); import anything but ``ros``.

Every import counts, also those inside functions. Run
``python -m pytest test/test_layers.py -q`` (or read :func:`import_graph`).
"""

from __future__ import annotations

import ast
from pathlib import Path

PKG = Path(__file__).resolve().parents[1] / "falm_monitor"
CORE = {"core", "estimator", "measure", "config", "adapters", "interfaces", "errors"}
LAYER_OF = {**{c: "core" for c in CORE}, "io": "io", "ros": "ros"}
MAY_IMPORT = {"core": {"core"}, "io": {"core", "io"}, "ros": {"core", "ros"},
              "commands": {"core", "io", "commands"}}


def _name(p: Path) -> str:
    parts = list(p.relative_to(PKG.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def import_graph() -> dict[str, set[str]]:
    """Module -> the falm_monitor modules it imports (every import, any depth)."""
    files = {_name(p): p for p in PKG.rglob("*.py")}
    graph: dict[str, set[str]] = {}
    for mod, p in files.items():
        pkg = mod if p.name == "__init__.py" else mod.rsplit(".", 1)[0]
        out = set()
        for node in ast.walk(ast.parse(p.read_text(encoding="utf-8"))):
            targets = []
            if isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    up = pkg.split(".")[:len(pkg.split(".")) - node.level + 1]
                    base = ".".join(up + ([node.module] if node.module else []))
                # `from pkg import sub` imports the submodule; `from mod import name` the module
                targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in files else base
                           for a in node.names]
            elif isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            for t in targets:
                while t and t not in files:
                    t = t.rsplit(".", 1)[0] if "." in t else ""
                if t and t != mod:
                    out.add(t)
        graph[mod] = out
    return graph


def layer(mod: str) -> str:
    parts = mod.split(".")
    return LAYER_OF.get(parts[1], "commands") if len(parts) > 1 else "commands"


def test_each_layer_imports_only_what_is_below_it():
    bad = [f"{m} ({layer(m)}) imports {t} ({layer(t)})"
           for m, ts in sorted(import_graph().items()) for t in sorted(ts)
           if layer(t) not in MAY_IMPORT[layer(m)] and t != "falm_monitor"]
    assert not bad, "\n".join(bad)


def test_no_import_cycle():
    """Tarjan's strongly connected components: every one a single module."""
    graph = import_graph()
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    cycles = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                cycles.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    assert not cycles, cycles


def test_no_module_over_500_lines():
    long = {_name(p): n for p in PKG.rglob("*.py")
            if (n := len(p.read_text(encoding="utf-8").splitlines())) > 500}
    assert not long, long


def test_log_formats_sit_behind_one_protocol():
    """Both backends are LogSources, and no module outside a backend asks which format
    it holds (no ``isinstance`` of a source class, not even one of the two)."""
    import re

    from falm_monitor.io.logs.bags import BagSource
    from falm_monitor.io.logs.source import LogSource
    from falm_monitor.io.logs.ulog import UlogSource

    for cls in (BagSource, UlogSource):
        for name in ("topics", "chunks", "stretch", "tf_start", "claimed_on", "rows",
                     "__enter__", "__exit__", "receive_lags"):
            # an attribute set in __init__ is declared on the class
            assert hasattr(cls, name) or name in cls.__annotations__, (cls.__name__, name)
    assert isinstance(UlogSource(Path("x.ulg")), LogSource)
    asks = re.compile(r"isinstance\([^)]*\b(BagSource|UlogSource)\b")
    offenders = [str(p.relative_to(PKG)) for p in PKG.rglob("*.py")
                 if asks.search(p.read_text(encoding="utf-8"))]
    assert offenders == []
    # no backend imports another (the formats' table sits below both), and each
    # format the table knows has its opener: the table's own, or the bag backend's
    from falm_monitor.io.logs.formats import MAGIC
    from falm_monitor.io.logs.reading import OPENERS

    graph = import_graph()
    backends = {"falm_monitor.io.logs.bags", "falm_monitor.io.logs.ulog"}
    assert all(not graph[b] & (backends - {b}) for b in backends)
    assert set(MAGIC.values()) - set(OPENERS) == {"mcap", "sqlite3", "ros1"}
    assert OPENERS["ulog"] is __import__("falm_monitor.io.logs.ulog").io.logs.ulog.open_ulog


#: the log readers: each format's backend and what they share
READERS = tuple(f"io/logs/{m}.py" for m in ("source", "bags", "bagread", "ros1bag", "ulog",
                                             "recover", "salvage", "formats", "reading"))


def test_logs_in_and_results_out_are_apart():
    """io.logs (reading logs) and io.results (writing a run) import nothing of each other."""
    graph = import_graph()
    for a, b in (("logs", "results"), ("results", "logs")):
        crossing = sorted(f"{m} -> {d}" for m, deps in graph.items()
                          if m.startswith(f"falm_monitor.io.{a}")
                          for d in deps if d.startswith(f"falm_monitor.io.{b}"))
        assert not crossing, crossing


def config_takers(text: str, where: str) -> list[str]:
    """Each function of ``text`` that takes the monitor's configuration, each import of it."""
    found = []
    for node in ast.walk(ast.parse(text)):
        if isinstance(node, ast.ImportFrom) and any(a.name == "MonitorConfig"
                                                    for a in node.names):
            found.append(f"{where}: imports MonitorConfig")
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            a = node.args
            for arg in [*a.posonlyargs, *a.args, *a.kwonlyargs]:
                ann = ast.unparse(arg.annotation) if arg.annotation is not None else ""
                if "MonitorConfig" in ann or arg.arg in ("config", "cfg"):
                    found.append(f"{where}: {node.name}({arg.arg})")
    return found


def test_no_reader_takes_the_monitors_configuration():
    """A reader yields what the log stores; which topics play which role is decided by
    :mod:`io.logs.resolve` and which fields are read by the adapter stage
    (:mod:`io.logs.extract`):
    no reader function takes the monitor's configuration, or imports it."""
    found = [f for rel in READERS
             for f in config_takers((PKG / rel).read_text(encoding="utf-8"), rel)]
    assert not found, found
    # the check finds each way a reader could take it
    bad = ("from ..config import MonitorConfig\n"
           "def chunks(src, plan, c: 'MonitorConfig'): ...\n"
           "class S:\n    def stretch(self, *, config=None): ...\n")
    assert config_takers(bad, "x") == ["x: imports MonitorConfig", "x: chunks(c)",
                                       "x: stretch(config)"]


def test_the_subcommands_do_not_import_the_command_that_loads_them():
    """cli.py imports each subcommand by name (importlib, when it runs): that is an edge
    of the graph too, so no subcommand may import cli back (their shared options and
    help formatter live in options.py)."""
    from falm_monitor.cli import _SUBCOMMANDS

    graph = import_graph()
    for _, module, _ in _SUBCOMMANDS:
        assert "falm_monitor.cli" not in graph[module], module


def test_no_private_name_is_imported_across_modules():
    """A name with a leading underscore is its module's own: another module that needs
    it needs a public name (an underscore name imported elsewhere is a hidden API)."""
    found = []
    for p in PKG.rglob("*.py"):
        for node in ast.walk(ast.parse(p.read_text(encoding="utf-8"))):
            if isinstance(node, ast.ImportFrom):
                found += [f"{_name(p)}: {node.module}.{a.name}" for a in node.names
                          if a.name.startswith("_") and not a.name.startswith("__")]
    assert not found, found


#: the names other modules hold one stage's object by, and the modules that own it:
#: only those write its attributes or fill its containers. A pipeline's, a reference
#: buffer's, a held queue's, a node's or a log source's insides change through its
#: own methods (``carry``, ``reset``, ``executed_by``, constructor arguments); the
#: records a pure step takes (the estimator's state, the pipeline's ``PipelineState``,
#: the counters) are written by the steps, by design, and are not stages.
STAGE_OWNERS = {
    "pipe": {"core/pipeline.py"}, "pipeline": {"core/pipeline.py"},
    # the pipeline's state record: written by the functions of (state, params, input)
    "ps": {"core/pipeline.py", "core/matching.py", "core/pipeline_batch.py"},
    "references": {"core/reference.py"}, "buf": {"core/reference.py"},
    "held": {"core/association.py"}, "tf": {"core/tf.py"},
    "estimator": {"estimator/transient.py"},
    "node": {"ros/node.py", "ros/params.py"},
    "src": {"io/logs/bags.py", "io/logs/bagread.py", "io/logs/ulog.py"},
}
RECORDS = {"counters"}
MUTATORS = {"append", "appendleft", "extend", "clear", "pop", "popleft", "insert", "remove",
            "update", "setdefault", "add", "discard", "sort"}


def _chain(e: ast.expr) -> tuple[str | None, list[str]]:
    names = []
    while isinstance(e, ast.Attribute):
        names.append(e.attr)
        e = e.value
    return (e.id if isinstance(e, ast.Name) else None), names[::-1]


def stage_writes(text: str, where: str) -> list[str]:
    """Each write, in ``text`` (module ``where``), to another stage's attributes."""
    out = []
    for node in ast.walk(ast.parse(text)):
        hits = []
        if isinstance(node, (ast.Assign, ast.AugAssign, ast.AnnAssign)):
            for t in node.targets if isinstance(node, ast.Assign) else [node.target]:
                hits += [a for a in ast.walk(t)
                         if isinstance(a, ast.Attribute) and isinstance(a.ctx, ast.Store)]
        elif isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute):
            recv = node.func.value  # pipe.held.queue.append(...): fills held's queue
            if (node.func.attr in MUTATORS and isinstance(recv, ast.Attribute)
                    and recv.attr not in STAGE_OWNERS):
                hits.append(recv)
        elif (isinstance(node, ast.Call) and isinstance(node.func, ast.Name)
              and node.func.id == "setattr" and node.args):
            hits.append(ast.Attribute(value=node.args[0], attr="?", ctx=ast.Store()))
        for h in hits:
            root, names = _chain(h)
            if root == "self":  # its own attribute, or one of a stage it holds
                root, names = (names[0], names[1:]) if len(names) > 1 else (None, [])
            # the innermost stage the chain passes through owns what is written
            stages = [n for n in (root, *names[:-1]) if n in STAGE_OWNERS]
            if (stages and names and where not in STAGE_OWNERS[stages[-1]]
                    and not RECORDS & set(names)):
                out.append((node.lineno, f"{where}:{node.lineno}: {ast.unparse(h)}"))
    return [w for _, w in sorted(out)]


def test_no_module_writes_another_stages_attributes():
    bad = [w for p in sorted(PKG.rglob("*.py"))
           for w in stage_writes(p.read_text(encoding="utf-8"),
                                 p.relative_to(PKG).as_posix())]
    assert not bad, "\n".join(bad)


def test_the_stage_write_check_sees_each_kind_of_write():
    """The check above can fail: each way of reaching into a stage is found."""
    code = ("def f(pipe, buf, node):\n"
            "    pipe.t_state = 1.0\n"
            "    buf.floor_t += 2\n"
            "    pipe.held.queue.append(3)\n"
            "    setattr(node, 'x', 4)\n"
            "    self.pipeline.aligner = None\n"
            "    pipe.counters.samples += 1\n"  # a record: allowed
            "    pipe.tf.add(1)\n")  # a stage's own method: allowed
    got = stage_writes(code, "core/matching.py")
    assert [g.split(": ")[1] for g in got] == [
        "pipe.t_state", "buf.floor_t", "pipe.held.queue", "node.?", "self.pipeline.aligner"]
    # the pipeline's own module writes its attributes, not its parts'
    assert stage_writes(code.replace("node", "q"), "core/pipeline.py") == [
        "core/pipeline.py:3: buf.floor_t", "core/pipeline.py:4: pipe.held.queue"]
