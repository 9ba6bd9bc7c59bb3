"""The hand-written type stubs (d2reg/_d2reg.pyi) against the extension module: every class,
function, method, property and parameter in one is in the other, with the same defaults."""

import ast
import inspect
import pathlib

import d2reg
from d2reg import _d2reg

STUBS = pathlib.Path(d2reg.__file__).with_name("_d2reg.pyi")


def stub_tree():
    return ast.parse(STUBS.read_text())


def params(fn):
    """(name, kind, default as source text) of a function definition's parameters."""
    a = fn.args
    out = []
    positional = a.posonlyargs + a.args
    defaults = [None] * (len(positional) - len(a.defaults)) + list(a.defaults)
    for arg, d in zip(positional, defaults):
        out.append((arg.arg, "positional", None if d is None else ast.literal_eval(d)))
    for arg, d in zip(a.kwonlyargs, a.kw_defaults):
        out.append((arg.arg, "keyword", None if d is None else ast.literal_eval(d)))
    if a.kwarg is not None:
        out.append((a.kwarg.arg, "varkw", None))
    return [p for p in out if p[0] != "self"]


def runtime_params(obj):
    out = []
    for p in inspect.signature(obj).parameters.values():
        if p.name == "self":
            continue
        kind = {p.KEYWORD_ONLY: "keyword", p.VAR_KEYWORD: "varkw"}.get(p.kind, "positional")
        default = None if p.default is p.empty else p.default
        out.append((p.name, kind, default))
    return out


def test_functions_match():
    for node in stub_tree().body:
        if isinstance(node, ast.FunctionDef):
            assert params(node) == runtime_params(getattr(_d2reg, node.name)), node.name


def test_classes_match():
    stubbed = set()
    for node in stub_tree().body:
        if not isinstance(node, ast.ClassDef):
            continue
        stubbed.add(node.name)
        cls = getattr(_d2reg, node.name)
        members = set()
        for item in node.body:
            if not isinstance(item, ast.FunctionDef):
                continue
            members.add(item.name)
            if item.name == "__init__":
                assert params(item) == runtime_params(cls), node.name
            elif not any(isinstance(d, ast.Name) and d.id == "property" for d in item.decorator_list):
                if not item.name.startswith("__"):
                    assert params(item) == runtime_params(getattr(cls, item.name)), item.name
            assert hasattr(cls, item.name), f"{node.name}.{item.name}"
        public = {n for n in vars(cls) if not n.startswith("_")}
        assert public <= members, f"{node.name}: not in the stubs: {public - members}"
    classes = {n for n, v in vars(_d2reg).items() if isinstance(v, type) and not n.startswith("_")}
    assert classes == stubbed


def test_every_public_function_is_stubbed():
    stubbed = {n.name for n in stub_tree().body if isinstance(n, ast.FunctionDef)}
    funcs = {n for n, v in vars(_d2reg).items() if callable(v) and not isinstance(v, type) and not n.startswith("_")}
    assert funcs == stubbed
