"""`guidedvla sessions list|show|gc`: find, inspect and clean analysis sessions."""

from __future__ import annotations

import argparse
import os
from collections import Counter, defaultdict
from datetime import datetime
from pathlib import Path

from guidedvla.errors import UserError
from sessions.cells import CELL_STATES
from sessions.layout import CACHE_DIR, MANIFEST
from sessions.store import Session


def _size(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    raise AssertionError


def _disk_usage(root: Path) -> tuple[int, float]:
    """Total bytes and latest mtime of the files under `root`."""
    total, latest = 0, root.stat().st_mtime
    for folder, _, files in os.walk(root):
        for name in files:
            st = os.stat(os.path.join(folder, name))
            total += st.st_size
            latest = max(latest, st.st_mtime)
    return total, latest


def _bound(table: dict) -> str:
    return ", ".join(f"{Path(e['path']).name}@{e['id'][:12]}" for e in table.values()) or "-"


def _find_sessions(root: Path) -> list[Path]:
    found = []
    for folder, dirs, files in os.walk(root):
        if MANIFEST in files:
            found.append(Path(folder))
            dirs.clear()  # a session's own folders hold no sessions
        else:
            dirs[:] = sorted(d for d in dirs if not d.startswith("."))
    return found


def _open(path: str, *, readonly: bool) -> Session:
    folder = Path(path)
    if not folder.is_dir():
        raise UserError(f"{folder} is not a folder; pass a session folder (see `guidedvla sessions list`)")
    return Session.open(folder, readonly=readonly)


def cmd_list(args: argparse.Namespace) -> int:
    root = Path(args.root)
    if not root.is_dir():
        raise UserError(f"{root} is not a folder; pass the folder to search for sessions")
    rows = []
    for folder in _find_sessions(root):
        try:
            session = Session.open(folder, readonly=True)
        except UserError as err:
            rows.append((str(folder), f"unreadable: {err}", "", "", "", ""))
            continue
        size, latest = _disk_usage(folder)
        rows.append(
            (
                str(folder),
                _bound(session.manifest.get("checkpoints", {})),
                _bound(session.manifest.get("datasets", {})),
                str(len(session.list_entries())),
                _size(size),
                datetime.fromtimestamp(latest).strftime("%Y-%m-%d %H:%M"),
            )
        )
    if not rows:
        print(f"no sessions under {root}")
        return 0
    rows.insert(0, ("SESSION", "CHECKPOINTS", "DATASET", "ENTRIES", "SIZE", "MODIFIED"))
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    for row in rows:
        print("  ".join(cell.ljust(w) for cell, w in zip(row, widths, strict=True)).rstrip())
    return 0


def cmd_show(args: argparse.Namespace) -> int:
    session = _open(args.dir, readonly=True)
    m = session.manifest
    code = m.get("code", {})
    print(f"session      {session.root}")
    print(f"created      {m.get('created')}   updated {m.get('updated')}")
    print(f"code         guidedvla-workbench {code.get('package')}, store schema {code.get('store')}")
    for title, table in (("checkpoints", "checkpoints"), ("datasets", "datasets")):
        print(f"{title:<12} {'-' if not m.get(table) else ''}".rstrip())
        for name, entry in m.get(table, {}).items():
            print(f"  {entry['id'][:16]}  {name}" + ("" if name == entry["path"] else f"  ({entry['path']})"))
    print(f"captures     {len(m.get('captures', {}))} spec(s)")
    counts: dict[str, Counter] = defaultdict(Counter)
    sizes: Counter = Counter()
    for info in session.list_entries():
        counts[info.namespace][session.entry_status(info).partition(":")[0]] += 1
        sizes[info.namespace] += info.size
    print(f"cache        {'-' if not counts else ''}".rstrip())
    for namespace, c in sorted(counts.items()):
        schema = m.get("schemas", {}).get(namespace, "?")
        print(
            f"  {namespace:<20} {c['valid']} valid, {c['stale']} stale, {c['corrupt']} corrupt"
            f"  {_size(sizes[namespace])}  (schema {schema})"
        )
    by_sweep: dict[str, Counter] = defaultdict(Counter)
    for cell in session.cells():
        by_sweep[cell.sweep][cell.status] += 1
        by_sweep[cell.sweep]["interrupted"] += cell.interrupted
    if by_sweep:
        print("cells")
        for sweep, c in sorted(by_sweep.items()):
            line = ", ".join(f"{c[s]} {s}" for s in CELL_STATES)
            print(
                f"  {sweep:<20} {line}" + (f" ({c['interrupted']} interrupted)" if c["interrupted"] else "")
            )
    for folder, files in session.artifacts().items():
        print(f"{folder:<12} {'-' if not files else ''}".rstrip())
        for path in files:
            print(f"  {path.relative_to(session.root / folder)}  {_size(path.stat().st_size)}")
    return 0


def cmd_gc(args: argparse.Namespace) -> int:
    session = _open(args.dir, readonly=args.dry_run)
    removals = session.gc(dry_run=args.dry_run)
    verb = "would remove" if args.dry_run else "removed"
    groups: dict[tuple[str, str, str], list[int]] = defaultdict(list)
    for r in removals:
        rel = r.path.parent.relative_to(session.root)
        where = rel.name if rel.parent == Path(CACHE_DIR) else str(rel)
        groups[(where, r.kind, r.reason)].append(r.size)
    for (where, kind, reason), sizes in sorted(groups.items()):
        what = "temp file(s)" if kind == "temp" else f"{kind} entr{'y' if len(sizes) == 1 else 'ies'}"
        print(f"{verb} {len(sizes)} {what} in {where} ({_size(sum(sizes))}): {reason}")
    freed = _size(sum(r.size for r in removals))
    print(
        f"{'would free' if args.dry_run else 'freed'} {freed} in {len(removals)} file(s) from {session.root}"
    )
    return 0


def register(subparsers) -> None:
    """Add `guidedvla sessions list|show|gc`."""
    parser = subparsers.add_parser(
        "sessions", help="list, inspect and clean analysis sessions", description=__doc__.splitlines()[0]
    )
    actions = parser.add_subparsers(dest="sessions_action", metavar="ACTION", required=True)
    p = actions.add_parser("list", help="sessions under a folder, one line each")
    p.add_argument("root", nargs="?", default=".", help="folder to search (default: current folder)")
    p.set_defaults(func=cmd_list)
    p = actions.add_parser(
        "show", help="manifest, cache entries per namespace, cells, results and recordings"
    )
    p.add_argument("dir", help="session folder")
    p.set_defaults(func=cmd_show)
    p = actions.add_parser(
        "gc",
        help="delete stale or corrupt cache entries and temp files left by crashes; print what was freed",
    )
    p.add_argument("dir", help="session folder")
    p.add_argument("--dry-run", action="store_true", help="only print what would be removed")
    p.set_defaults(func=cmd_gc)
