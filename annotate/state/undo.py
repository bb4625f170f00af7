"""Undo as deltas: each edit is a list of small operations on the per-view state, not a copy of it.

An operation is one of
  ("add", view, list_name, item)            an item (point/stroke dict) appended to a list
  ("remove", view, list_name, index, item)  an item removed from position ``index``
  ("set", view, field, key, old, new)       ``state[view][field]`` (or ``[field][key]``) changed
Items are never mutated once stored, so an operation can hold them by reference: an edit costs
memory for what it changed only, whatever the session's size.

Undo is per view: the entry undone is the latest one *made in* that view (a propagated click is
one entry of its view, and undoing it also takes back its copies in other views; the touched views
are returned so the UI can show them). Undoing an older entry after newer ones in other views is
safe: every inverse skips what is no longer there (a removed item, a value changed since).
"""
from __future__ import annotations

from dataclasses import dataclass, field

MISSING = object()  # "no such key" for set operations on dicts (choices)
MAX_ENTRIES = 2000


@dataclass
class Entry:
    view: str | None  # the view the edit was made in
    what: str  # "click", "stroke", ... for the UI's feedback line
    ops: list = field(default_factory=list)

    @property
    def views(self) -> list[str]:
        return list(dict.fromkeys(op[1] for op in self.ops))


def get_field(vs: dict, fld: str, key):
    """``vs[fld]``, or ``vs[fld][key]`` (MISSING when absent) when a key is given."""
    return vs[fld] if key is None else vs[fld].get(key, MISSING)


def set_field(vs: dict, fld: str, key, value) -> None:
    """The inverse of :func:`get_field`: MISSING removes the key."""
    if key is None:
        vs[fld] = value
    elif value is MISSING:
        vs[fld].pop(key, None)
    else:
        vs[fld][key] = value


def apply(views: dict, op, forward: bool) -> bool:
    """Do (forward) or undo one operation on ``views``; False when there was nothing to do."""
    kind, view = op[0], op[1]
    vs = views[view]
    if kind == "set":
        _k, _v, fld, key, old, new = op
        want, put = (old, new) if forward else (new, old)
        if get_field(vs, fld, key) != want:
            return False
        set_field(vs, fld, key, put)
        return True
    lst = vs[op[2]]
    item = op[-1]
    present = any(x is item or x.get("id") == item.get("id") for x in lst)
    adding = (kind == "add") == forward
    if adding:
        if present:
            return False
        index = len(lst) if kind == "add" else min(op[3], len(lst))
        lst.insert(index, item)
        return True
    if not present:
        return False
    lst[:] = [x for x in lst if x.get("id") != item.get("id")]
    return True


class History:
    """Undo and redo stacks of :class:`Entry`, bounded, selectable per view."""

    def __init__(self, limit: int = MAX_ENTRIES):
        self.limit = limit
        self.done: list[Entry] = []
        self.undone: list[Entry] = []
        self._count_key, self._counts = None, {}

    def push(self, entry: Entry) -> None:
        if not entry.ops:
            return
        self.done.append(entry)
        del self.done[:-self.limit]
        self.undone.clear()

    @staticmethod
    def _pop(stack: list[Entry], view: str | None) -> Entry | None:
        for i in range(len(stack) - 1, -1, -1):
            if view is None or stack[i].view == view:
                return stack.pop(i)
        return None

    def undo(self, views: dict, view: str | None = None) -> Entry | None:
        e = self._pop(self.done, view)
        if e is not None:
            for op in reversed(e.ops):
                apply(views, op, forward=False)
            self.undone.append(e)
        return e

    def redo(self, views: dict, view: str | None = None) -> Entry | None:
        e = self._pop(self.undone, view)
        if e is not None:
            for op in e.ops:
                apply(views, op, forward=True)
            self.done.append(e)
        return e

    def count(self, view: str | None = None) -> tuple[int, int]:
        """(undoable, redoable) entries of a view (all views for None)."""
        if view is None:
            return len(self.done), len(self.undone)
        key = (len(self.done), len(self.undone), id(self.done[-1]) if self.done else 0,
               id(self.undone[-1]) if self.undone else 0)
        if self._count_key != key:  # recount after any change (cheap next to an edit)
            self._counts = {}
            for i, stack in enumerate((self.done, self.undone)):
                for e in stack:
                    c = self._counts.setdefault(e.view, [0, 0])
                    c[i] += 1
            self._count_key = key
        c = self._counts.get(view, [0, 0])
        return c[0], c[1]

    def clear(self) -> None:
        self.done.clear()
        self.undone.clear()
