#!/usr/bin/env python3
"""The import graph between the files of each crate, from their `use` lines and `crate::`/`super::`
paths; fails (exit 1) when files of one crate import each other in a circle.

    python3 tests/import_graph.py                 # check every crate, print each one's layer order
    python3 tests/import_graph.py --dot engine | tred | dot -Tsvg > docs/engine-imports.svg

A file is a node. An edge a -> b means a names an item of b: `use crate::b::X`, `crate::b::X` in
code, or `super::X` / `self::X` resolved from a's module. A path that ends at a module which only
re-exports the item (`pub use child::X` in a mod.rs or lib.rs) is followed to the child that
defines it, so re-exports add no edge of their own. A module's own `mod child;` lines are not
edges, and neither are `#[cfg(test)]` modules' imports (tests may reach anywhere). Comments and
string literals are ignored.
"""
import argparse
import os
import re
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CRATES = {
    "engine": "engine/src",
    "loader": "loader/src",
    "models": "models/src",
    "runtime": "runtime/src",
    "cli": "cli/src",
    "capi": "capi/src",
    "python": "python/rust",
    "test-support": "tests/support/src",
}


def strip(text):
    """Source without comments, string literals and the `#[cfg(test)] mod tests { .. }` block."""
    out, i, n = [], 0, len(text)
    while i < n:
        c = text[i]
        if text.startswith("//", i):
            j = text.find("\n", i)
            i = n if j < 0 else j
        elif text.startswith("/*", i):
            j = text.find("*/", i + 2)
            i = n if j < 0 else j + 2
        elif c == '"' or (c == "r" and re.match(r'r#*"', text[i:]) and (i == 0 or not text[i - 1].isalnum())):
            m = re.match(r'r(#*)"', text[i:])
            if m:
                end = '"' + m.group(1)
                j = text.find(end, i + len(m.group(0)))
                i = n if j < 0 else j + len(end)
            else:
                j = i + 1
                while j < n and text[j] != '"':
                    j += 2 if text[j] == "\\" else 1
                i = j + 1
            out.append('""')
        elif c == "'" and re.match(r"'(\\.|[^\\'])'", text[i:]):
            i += len(re.match(r"'(\\.|[^\\'])'", text[i:]).group(0))
            out.append("' '")
        else:
            out.append(c)
            i += 1
    src = "".join(out)
    m = re.search(r"#\[cfg\(test\)\]\s*mod\s+\w+\s*\{", src)
    if m:
        depth, j = 1, m.end()
        while j < len(src) and depth:
            depth += {"{": 1, "}": -1}.get(src[j], 0)
            j += 1
        src = src[: m.start()] + src[j:]
    return src


def modules(src_dir):
    """{module path tuple: file}, e.g. ("kernels", "gemm") -> engine/src/kernels/gemm.rs."""
    mods = {}
    for dirpath, _, files in os.walk(src_dir):
        for f in files:
            if not f.endswith(".rs"):
                continue
            rel = os.path.relpath(os.path.join(dirpath, f), src_dir)
            parts = rel[:-3].split(os.sep)
            if parts[-1] in ("mod", "lib", "main"):
                parts = parts[:-1]
            mods[tuple(parts)] = os.path.join(dirpath, f)
    return mods


def use_paths(src, children):
    """Every path the source names into its crate: `crate::a::b`, `super::a`, `self::a`, and a
    path that starts with one of the module's `children` (`gemm::Linear`, relative since Rust
    2018), with `use` groups (`use crate::a::{b, c::D}`) expanded."""
    paths = []
    for m in re.finditer(r"\buse\s+([^;]+);", src):
        paths.extend(expand_group(m.group(1).strip()))
    for m in re.finditer(r"(?<![\w:])((?:crate|super|self)(?:::(?:super|\w+))+)", src):
        paths.append(m.group(1))
    for c in children:
        for m in re.finditer(r"(?<![\w:])(" + re.escape(c) + r"(?:::\w+)+)", src):
            paths.append(m.group(1))
    return [p if p.split("::")[0] in ("crate", "super", "self") or p.split("::")[0] not in children else "self::" + p
            for p in paths]


def expand_group(tree):
    tree = re.sub(r"\s+", "", tree)
    if "{" not in tree:
        return [tree.split(" as ")[0]]
    head, _, rest = tree.partition("{")
    body = rest[: rest.rfind("}")]
    parts, depth, cur = [], 0, ""
    for ch in body:
        if ch == "," and depth == 0:
            parts.append(cur)
            cur = ""
            continue
        depth += {"{": 1, "}": -1}.get(ch, 0)
        cur += ch
    parts.append(cur)
    out = []
    for p in filter(None, parts):
        out.extend(head + q if q != "self" else head.rstrip(":") for q in expand_group(p))
    return out


def reexports(src):
    """{item name: child module name} for a module's `pub use child::...` lines."""
    names = {}
    for m in re.finditer(r"\bpub(?:\([^)]*\))?\s+use\s+([^;]+);", src):
        for p in expand_group(m.group(1).strip()):
            segs = [s for s in re.sub(r"\bas\b.*", "", p).split("::") if s]
            if len(segs) >= 2 and segs[0] not in ("crate", "super", "self", "std", "wgpu"):
                names[segs[-1]] = segs[0]
            elif len(segs) >= 3 and segs[0] in ("self",):
                names[segs[-1]] = segs[1]
    return names


def resolve(path, here, mods, exports):
    """The module file a path lands in (following re-exports), or None outside the crate."""
    segs = path.split("::")
    if segs[0] == "crate":
        base, segs = (), segs[1:]
    elif segs[0] in ("self", "super"):
        base = here
        while segs and segs[0] in ("self", "super"):
            if segs[0] == "super":
                base = base[:-1]
            segs = segs[1:]
    else:
        return None
    mod = base
    for s in segs:
        if mod + (s,) in mods:
            mod = mod + (s,)
        else:
            # `s` is an item of `mod`: where does `mod` get it from?
            seen = set()
            while s in exports.get(mod, {}) and mod not in seen:
                seen.add(mod)
                child = mod + (exports[mod][s],)
                if child not in mods:
                    break
                mod = child
            break
    return mod


def graph(crate):
    src_dir = os.path.join(ROOT, CRATES[crate])
    mods = modules(src_dir)
    texts = {m: strip(open(f, encoding="utf-8").read()) for m, f in mods.items()}
    exports = {m: reexports(t) for m, t in texts.items()}
    edges = set()
    for m, t in texts.items():
        children = {k[-1] for k in mods if len(k) == len(m) + 1 and k[: len(m)] == m}
        for p in use_paths(t, children):
            target = resolve(p, m, mods, exports)
            if target is not None and target != m and target in mods:
                edges.add((m, target))
    names = {m: "/".join(m) if m else "lib" for m in mods}
    return names, edges


def cycles(names, edges):
    """Strongly connected components of more than one node (Tarjan)."""
    adj = {n: [] for n in names}
    for a, b in edges:
        adj[a].append(b)
    index, low, stack, on, out, counter = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in adj[v]:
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
                out.append(comp)

    sys.setrecursionlimit(10000)
    for v in adj:
        if v not in index:
            visit(v)
    return out


def layers(names, edges):
    """Each node's depth: 0 imports nothing of the crate, n imports something of depth n - 1."""
    depth = {}

    def d(v, trail=()):
        if v in depth:
            return depth[v]
        if v in trail:
            return 0
        deps = [b for a, b in edges if a == v]
        depth[v] = 1 + max((d(b, trail + (v,)) for b in deps), default=-1)
        return depth[v]

    for v in names:
        d(v)
    return depth


def dot(crate, names, edges):
    depth = layers(names, edges)
    lines = [f'digraph "{crate}" {{', "  rankdir=BT;", '  node [shape=box, fontname="monospace", fontsize=10];']
    for lvl in sorted(set(depth.values())):
        group = " ".join(f'"{names[v]}"' for v in sorted(names, key=names.get) if depth[v] == lvl)
        lines.append(f"  {{ rank=same; {group} }}")
    for a, b in sorted(edges, key=lambda e: (names[e[0]], names[e[1]])):
        lines.append(f'  "{names[a]}" -> "{names[b]}";')
    lines.append("}")
    return "\n".join(lines) + "\n"


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dot", metavar="CRATE", choices=sorted(CRATES), help="print CRATE's graph in Graphviz")
    args = ap.parse_args()
    if args.dot:
        names, edges = graph(args.dot)
        sys.stdout.write(dot(args.dot, names, edges))
        return 0
    failed = False
    for crate in CRATES:
        if not os.path.isdir(os.path.join(ROOT, CRATES[crate])):
            continue
        names, edges = graph(crate)
        found = cycles(names, edges)
        if found:
            failed = True
            for comp in found:
                members = sorted(names[v] for v in comp)
                inside = sorted(f"{names[a]} -> {names[b]}" for a, b in edges if a in comp and b in comp)
                print(f"{crate}: import circle among {', '.join(members)}:\n    " + "\n    ".join(inside))
        else:
            depth = layers(names, edges)
            order = " < ".join(
                ", ".join(sorted(names[v] for v in names if depth[v] == lvl)) for lvl in sorted(set(depth.values()))
            )
            print(f"{crate}: no import circle ({len(names)} files, {len(edges)} imports): {order}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
