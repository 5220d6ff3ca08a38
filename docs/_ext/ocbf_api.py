"""``.. ocbf-module:: NAME``: the API of one module, each object at its defining module only.

``automodule`` with ``:members:`` documents every name in a module's ``__all__``, including the
names it re-exports (``ocbf_gym.MPC`` is ``ocbf_gym.mpc.core.MPC``), which would document one
object several times.  This directive lists only the names of ``__all__`` that the module
itself defines (a top-level ``def``, ``class`` or assignment in its source); a package's
re-exports appear in its page as a table of links to their canonical entries.

Options:
    exclude: names documented elsewhere (the environment classes have their own pages).

Cross-references to a re-exported name (``:class:`ocbf_gym.mpc.MPCSettings```, or
``:class:`SafetyFilter``` inside :mod:`ocbf_gym.wrappers`) resolve to the canonical entry: a
reference the Python domain cannot resolve is looked up by importing it (its canonical
``__module__.__qualname__``), else by a unique suffix match among the documented objects.
"""

from __future__ import annotations

import ast
import importlib
import inspect
import sys

from docutils import nodes
from docutils.parsers.rst import directives
from docutils.statemachine import StringList
from sphinx.util.docutils import SphinxDirective


def defined_names(module) -> set[str]:
    """Top-level names bound by the module's own source (not imported)."""
    try:
        tree = ast.parse(inspect.getsource(module))
    except (OSError, TypeError):
        return set()
    names: set[str] = set()
    for node in tree.body:
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            names.add(node.name)
        elif isinstance(node, ast.Assign):
            for target in node.targets:
                for sub in ast.walk(target):
                    if isinstance(sub, ast.Name):
                        names.add(sub.id)
        elif isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            names.add(node.target.id)
    return names


def canonical(obj, name: str) -> str | None:
    """Dotted path of the module that defines ``obj``, bound to ``name`` there."""
    if inspect.ismodule(obj):
        return obj.__name__
    mod = getattr(obj, "__module__", None)
    if inspect.isclass(obj) or inspect.isfunction(obj):
        return mod if isinstance(mod, str) and mod.startswith("ocbf_gym") else None
    for modname, module in sorted(sys.modules.items()):  # a constant: where it is assigned
        if (
            modname.startswith("ocbf_gym")
            and vars(module).get(name, None) is obj
            and name in defined_names(module)
        ):
            return modname
    return None


class OcbfModule(SphinxDirective):
    required_arguments = 1
    has_content = False
    option_spec = {"exclude": directives.unchanged}

    def run(self) -> list[nodes.Node]:
        modname = self.arguments[0]
        module = importlib.import_module(modname)
        public = list(getattr(module, "__all__", ()))
        own = defined_names(module)
        exclude = {n.strip() for n in self.options.get("exclude", "").split(",") if n.strip()}
        members = [n for n in public if n in own and n not in exclude and n != "__version__"]
        lines = [f".. automodule:: {modname}"]
        lines.append(f"   :members: {', '.join(members)}" if members else "   :no-members:")
        lines.append("")
        imported = [n for n in public if n not in own and n not in exclude]
        rows = []
        for name in imported:
            obj = getattr(module, name)
            if inspect.ismodule(obj):
                rows.append((name, f":mod:`~{obj.__name__}`"))
                continue
            where = canonical(obj, name)
            if where is None:
                continue
            role = "class" if inspect.isclass(obj) else "func" if callable(obj) else "data"
            rows.append((name, f":{role}:`{where}.{name}`"))
        if rows:
            lines += [
                f"Re-exported by ``{modname}`` (each is documented at its defining module):",
                "",
                ".. list-table::",
                "   :widths: 30 70",
                "",
            ]
            for name, ref in rows:
                lines += [f"   * - ``{name}``", f"     - {ref}"]
            lines.append("")
        container = nodes.container()
        self.state.nested_parse(StringList(lines, source=f"<ocbf-module {modname}>"), 0, container)
        return container.children


def _import(dotted: str):
    """The object at ``dotted`` (a module path, then attributes), or None."""
    parts = dotted.split(".")
    for i in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:i]))
        except ImportError:
            continue
        try:
            for attr in parts[i:]:
                obj = getattr(obj, attr)
        except AttributeError:
            return None
        return obj
    return None


def _canonical_name(obj) -> str | None:
    mod = getattr(obj, "__module__", None)
    qual = getattr(obj, "__qualname__", None)
    if inspect.ismodule(obj):
        return obj.__name__
    if isinstance(mod, str) and isinstance(qual, str) and mod.startswith("ocbf_gym"):
        return f"{mod}.{qual}"
    return None


def resolve_alias(app, env, node, contnode):
    """``missing-reference``: resolve a reference to an ocbf_gym object by another name."""
    if node.get("refdomain") != "py":
        return None
    target = node.get("reftarget", "")
    if not target or target.startswith("~"):
        target = target.lstrip("~")
    module = node.get("py:module") or ""
    domain = env.get_domain("py")
    objects = domain.objects  # fullname -> ObjectEntry
    prefixes = [""]
    parts = module.split(".") if module else []
    prefixes += [".".join(parts[:i]) + "." for i in range(len(parts), 0, -1)]
    candidates: list[str] = []
    for prefix in prefixes:
        full = prefix + target
        if not full.startswith("ocbf_gym"):
            continue
        obj = _import(full)
        if obj is None:
            # a method or attribute of a re-exported class: resolve the owner, keep the rest
            head, _, tail = full.rpartition(".")
            owner = _import(head)
            name = _canonical_name(owner) if owner is not None else None
            if name:
                candidates.append(f"{name}.{tail}")
            continue
        name = _canonical_name(obj)
        if name:
            candidates.append(name)
        else:  # data (a constant re-exported): the documented name holding the same object
            last = "." + full.rpartition(".")[2]
            candidates += [n for n in objects if n.endswith(last) and _import(n) is obj]
    suffix = "." + target
    matches = [n for n in objects if n.endswith(suffix)]
    if len(matches) == 1:
        candidates.append(matches[0])
    for name in candidates:
        if name in objects:
            typ = node.get("reftype")
            new = node.deepcopy()
            new["reftarget"] = name
            new["refspecific"] = False
            result = domain.resolve_xref(
                env, node.get("refdoc", ""), app.builder, typ, name, new, contnode
            )
            if result is None:  # the role's type differs (a class named by :func:, ...)
                result = domain.resolve_any_xref(
                    env, node.get("refdoc", ""), app.builder, name, new, contnode
                )
                result = result[0][1] if result else None
            if result is not None:
                return result
    return None


def setup(app):
    app.add_directive("ocbf-module", OcbfModule)
    app.connect("missing-reference", resolve_alias)
    return {"version": "1", "parallel_read_safe": True, "parallel_write_safe": True}
