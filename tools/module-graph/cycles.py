#!/usr/bin/env python3
"""Module cycles in the workspace's crates: an edge a -> b when a file of module a names module b
by path in code (`use crate::b`, `crate::b::f`, `super::b`, `super::super::b`; comments and
doc links left out); edges between a module
and its own ancestors are left out (a child using its parent's items, a parent re-exporting its
child's, is Rust's normal layout). Prints each strongly connected component of more than one
module and exits 1 if there is one.

It also checks the rule of `stages/src/kinds/`: a module under `kinds/<a>` never names a module
under `kinds/<b>` for another kind b (what two kinds share lives in `tables/`, `io/` or
`models/`); each such edge is printed and the exit status is 1.

    python3 tools/module-graph/cycles.py            # from the repository root
"""
import os
import re
import sys

CRATES = ["pipeline/src", "stages/src", "stages/geom/src", "stages/nn/src"]
PATH = re.compile(r"\b(crate|super(?:::super)*)((?:::[a-z_][a-z0-9_]*)+)")


def modules(src):
    mods = {}
    for dirpath, _, files in os.walk(src):
        for f in files:
            if not f.endswith(".rs"):
                continue
            rel = os.path.relpath(os.path.join(dirpath, f), src)[:-3].split(os.sep)
            if rel[-1] in ("mod", "lib", "main"):
                rel = rel[:-1]
            if rel and rel[-1] == "main":
                continue
            mods[tuple(rel)] = os.path.join(dirpath, f)
    return mods


def resolve(names, mods):
    # The longest prefix of `names` that is a module.
    for k in range(len(names), 0, -1):
        if tuple(names[:k]) in mods:
            return tuple(names[:k])
    return ()


def edges(mods):
    out = {m: set() for m in mods}
    for m, path in mods.items():
        # Code only: a doc link to another module is not a dependency.
        text = "\n".join(
            ln for ln in open(path, encoding="utf-8") if not ln.lstrip().startswith("//")
        )
        is_dir_mod = path.endswith(("mod.rs", "lib.rs"))
        for head, tail in PATH.findall(text):
            names = [n for n in tail.split("::") if n]
            if head == "crate":
                base = []
            else:
                ups = head.count("super")
                here = list(m) if is_dir_mod else list(m[:-1])
                base = here[: len(here) - (ups - 1)] if ups > 1 else here
                if ups > len(here) + 1:
                    continue
            target = resolve(base + names, mods)
            if target and target != m and target != m[: len(target)] and m != target[: len(m)]:
                out[m].add(target)
    return out


def sccs(graph):
    index, low, stack, on, res, counter = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph[v]:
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
            res.append(comp)

    sys.setrecursionlimit(10000)
    for v in graph:
        if v not in index:
            visit(v)
    return [c for c in res if len(c) > 1]


KINDS_CRATE = "stages/src"
GROUPED = re.compile(r"\bcrate::kinds::\{")


def kind_of(m):
    return m[1] if len(m) > 1 and m[0] == "kinds" else None


def kind_violations(mods, graph):
    out = []
    for m, targets in graph.items():
        a = kind_of(m)
        if a is None:
            continue
        for t in sorted(targets):
            b = kind_of(t)
            if b is not None and b != a:
                out.append(f"{'::'.join(m)} -> {'::'.join(t)}")
        code = "\n".join(
            ln for ln in open(mods[m], encoding="utf-8") if not ln.lstrip().startswith("//")
        )
        if GROUPED.search(code):
            out.append(f"{'::'.join(m)} -> crate::kinds::{{...}} (name one kind per path)")
    return out


found = False
for crate in CRATES:
    mods = modules(crate)
    graph = edges(mods)
    for comp in sccs(graph):
        found = True
        print(f"{crate}: cycle among " + ", ".join("::".join(c) or "<root>" for c in sorted(comp)))
    print(f"{crate}: {len(mods)} modules checked")
    if crate == KINDS_CRATE:
        kinds = sorted({kind_of(m) for m in mods if kind_of(m)})
        bad = kind_violations(mods, graph)
        for v in bad:
            print(f"{crate}: a kind imports another kind: {v}")
        found = found or bool(bad)
        print(f"{crate}: {len(kinds)} kinds checked for kind-to-kind imports, {len(bad)} found")
sys.exit(1 if found else 0)
