"""The package's shape (docs/architecture.md): data flows one way between the stage folders,
no import cycles, modules hold one concept (a size bound), and build() reads as its stages."""

import ast
from pathlib import Path

import mmbuild

PKG = Path(mmbuild.__file__).resolve().parent

#: a folder (or top-level module) may import only from its own rank or lower ranks; the data
#: sets are two: the synthetic faces (which the library ships as its reference face) low, the
#: ICT-FaceKit samples and correspondence metrics (evaluation helpers using the model) high
RANK = {"errors": 0, "mesh": 0, "landmarks": 0, "progress": 0, "engine": 0, "memo": 0, "io": 1, "geometry": 2,
        "datasets.synth": 2, "datasets.folders": 2, "uv": 3, "correspond": 4, "align": 5, "model": 6, "datasets": 7,
        "build": 7, "report": 7, "web": 0, "bench": 8, "cli": 9, "__main__": 9}


def _modules():
    for p in sorted(PKG.rglob("*.py")):
        rel = p.relative_to(PKG).with_suffix("")
        parts = [x for x in rel.parts if x != "__init__"]
        yield "mmbuild" + "".join("." + x for x in parts), p


def _imports(path: Path, *, top_level_only: bool):
    tree = ast.parse(path.read_text())
    nodes = tree.body if top_level_only else ast.walk(tree)
    for n in nodes:
        if isinstance(n, ast.ImportFrom) and n.module and n.module.startswith("mmbuild"):
            yield n.module
        elif isinstance(n, ast.Import):
            for a in n.names:
                if a.name.startswith("mmbuild"):
                    yield a.name


def _folder(module: str) -> str:
    parts = module.split(".")
    if len(parts) > 2 and ".".join(parts[1:3]) in RANK:
        return ".".join(parts[1:3])
    return parts[1] if len(parts) > 1 else "mmbuild"


def test_every_module_has_a_rank():
    assert {_folder(m) for m, _ in _modules()} - {"mmbuild", "shaders"} <= set(RANK)
    assert "datasets" in RANK and "datasets.synth" in RANK


def test_imports_flow_one_way():
    backward = []
    for mod, path in _modules():
        a = _folder(mod)
        for dep in _imports(path, top_level_only=False):
            b = _folder(dep)
            if a in RANK and b in RANK and RANK[b] > RANK[a]:
                backward.append(f"{mod} imports {dep}")
    assert not backward, backward


def test_no_import_cycles_at_module_level():
    deps = {mod: set(_imports(path, top_level_only=True)) for mod, path in _modules()}
    cycles = []

    def visit(m, stack, seen):
        if m in stack:
            cycles.append(stack[stack.index(m):] + [m])
            return
        if m in seen:
            return
        seen.add(m)
        for d in deps.get(m, ()):
            visit(d, stack + [m], seen)

    for m in deps:
        visit(m, [], set())
    # a package importing its own submodule for re-export is not a cycle of concepts
    cycles = [c for c in cycles if not all(x == c[0] or x.startswith(c[0] + ".") or c[0].startswith(x + ".")
                                           for x in c)]
    assert not cycles, cycles[:3]


def test_no_module_over_a_thousand_lines():
    big = {mod: n for mod, path in _modules() if (n := len(path.read_text().splitlines())) > 1000}
    assert not big, big


def test_build_reads_as_its_stages():
    from mmbuild.build import pipeline

    tree = ast.parse(Path(pipeline.__file__).read_text())
    fn = next(n for n in tree.body if isinstance(n, ast.FunctionDef) and n.name == "build")
    assert fn.end_lineno - fn.lineno + 1 <= 80
    called = [n.func.id for n in ast.walk(fn) if isinstance(n, ast.Call) and isinstance(n.func, ast.Name)]
    order = ["correspond_stage", "unwrap_stage", "align_stage", "template_stage", "resample_stage", "model_stage",
             "export_stage"]
    assert [c for c in called if c in order] == order
