"""Values that arrive from the browser, checked on the server before anything uses them.

A viser client sets any control's value with one websocket message, and viser 1.1.1 only casts it to the
control's type: a slider that stops at 20 takes 1,000,000, a float slider nan, a dropdown any text, a disabled
checkbox a tick; the same message can rewrite the handle's own min / max / options. So `Controls` snapshots
what each control declared when its panel built it, and checks the current values against that snapshot.
"""

from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Callable
from typing import Any

import viser

from guidedvla.errors import UserError

TEXT_LIMIT = 200  # characters a text box may hold


@dataclasses.dataclass(frozen=True)
class Declared:
    """What one control offered the page when it was built."""

    label: str
    kind: type  # bool, int, float or str
    low: float | None = None
    high: float | None = None
    options: tuple[str, ...] | None = None
    disabled: bool = False
    initial: Any = None
    hint: str | None = None  # a disabled control's hint says why it is disabled

    @classmethod
    def of(cls, handle: viser.GuiInputHandle) -> Declared:
        kind = type(handle.value)
        common = {"label": handle.label, "kind": kind, "disabled": handle.disabled, "initial": handle.value}
        common["hint"] = handle.hint
        if isinstance(handle, viser.GuiSliderHandle | viser.GuiNumberHandle):
            return cls(low=handle.min, high=handle.max, **common)
        if isinstance(handle, viser.GuiDropdownHandle):
            return cls(options=tuple(handle.options), **common)
        if isinstance(handle, viser.GuiCheckboxHandle | viser.GuiTextHandle):
            return cls(**common)
        raise TypeError(f"no declared range for a {type(handle).__name__}")

    def check(self, value: Any) -> Any:
        """`value` if the control could have offered it, else UserError naming the control and what it offers."""
        if self.disabled:
            if value != self.initial:
                why = f"({self.hint})" if self.hint else "for this checkpoint"
                raise UserError(f"{self.label} is disabled {why}; it cannot be set to {value!r}")
            return value
        if self.kind is bool:
            ok, offers = isinstance(value, bool), "on or off"
        elif self.kind in (int, float):
            ok = (
                isinstance(value, int | float)
                and not isinstance(value, bool)
                and math.isfinite(value)
                and (self.kind is float or value == int(value))
                and (self.low is None or value >= self.low)
                and (self.high is None or value <= self.high)
            )
            bounds = [f"{word} {b:g}" for word, b in (("from", self.low), ("to", self.high)) if b is not None]
            offers = " ".join([f"{'whole ' if self.kind is int else ''}numbers", *bounds])
        elif self.options is not None:
            ok, offers = value in self.options, "one of " + ", ".join(self.options)
        else:
            ok = isinstance(value, str) and len(value) <= TEXT_LIMIT and value.isprintable()
            offers = f"printable text of at most {TEXT_LIMIT} characters"
        if not ok:
            shown = repr(value) if len(repr(value)) <= 40 else repr(value)[:40] + "…"
            raise UserError(f"{self.label} = {shown} is not a value this page offers ({offers})")
        return self.kind(value)


def plain(text: object) -> str:
    """`text` as literal text inside a markdown element: viser renders a markdown element's HTML unsanitised,
    so text that carries anything a browser sent (a name, an error quoting it) has every HTML and markdown
    character written as an entity: it shows as typed and never becomes markup, a link or a table cell
    (`html.unescape` gives the text back)."""
    return re.sub(r"[&<>\\`*_{}\[\]()#+!|~]", lambda m: f"&#{ord(m.group())};", str(text))


class Controls:
    """A panel's input controls by name, with what each declared when built (see the module docstring)."""

    def __init__(self, **handles: viser.GuiInputHandle):
        self._handles = handles
        self._declared = {name: Declared.of(h) for name, h in handles.items()}

    def values(self) -> dict[str, Any]:
        """Every control's current value, checked; UserError names the first one the page could not offer."""
        return {name: self._declared[name].check(h.value) for name, h in self._handles.items()}

    def value(self, name: str) -> Any:
        """One control's current value, checked (UserError as in `values`)."""
        return self._declared[name].check(self._handles[name].value)

    def read(self, wb, name: str, fallback: Any) -> Any:
        """One control's checked value, or (told in the page) `fallback` when the page could not offer it."""
        try:
            return self.value(name)
        except UserError as err:
            wb.notify(f"{err}; using {fallback!r}")
            return fallback


def submit_checked(
    ui,
    title: str | Callable[[Any], str],
    read: Callable[[], Any],
    job: Callable[[Any, Any], None],
    key: str | None = None,
    result: Any = None,
):
    """Run `job(job_handle, read())` on the shared job queue (listed on every page, with progress and cancel);
    returns the `Job`, or None. `read` checks the browser's values (raising UserError); a value it refuses is
    told in the page and nothing is submitted. The job gets the values checked here, not values read again
    later (a message arriving in between cannot change what runs). `title` may name the values
    (`title(values)`); `key` and `result` as `ClientView.submit`."""
    try:
        values = read()
    except UserError as err:
        ui.notify(f"{err}; nothing was run")
        return None
    name = title(values) if callable(title) else title
    return ui.submit(name, lambda handle: job(handle, values), key=key, result=result)


def telling(read: Callable[[], Any], markdown) -> Callable[[], Any]:
    """`read` for `submit_checked` whose refusal (UserError) is also written into the panel's `markdown`, beside
    the status line where `submit_checked` tells it."""

    def checked():
        try:
            return read()
        except UserError as err:
            markdown.content = plain(err)
            raise

    return checked


_CLICK_SCRIPT = """
(function () {
  function textInput() {
    const label = [...document.querySelectorAll('label')].find(l => l.textContent.trim() === %(label)s);
    let row = label;
    for (let i = 0; row && i < 6; i++, row = row.parentElement) {
      const input = row.querySelector('input[type=text], input:not([type])');
      if (input) return input;
    }
    return null;
  }
  function hook() {
    document.querySelectorAll('.js-plotly-plot').forEach(function (div) {
      const title = div.layout && div.layout.title && (div.layout.title.text || div.layout.title);
      if (!div.on || String(title || '').indexOf(%(title)s) < 0 || div.%(marker)s === div.data) return;
      div.%(marker)s = div.data;
      if (div.removeAllListeners) div.removeAllListeners('plotly_click');
      div.on('plotly_click', function (ev) {
        const p = ev.points && ev.points[0];
        const input = textInput();
        if (!p || !input) return;
        const pair = p.customdata || [p.y, p.x];
        const setter = Object.getOwnPropertyDescriptor(HTMLInputElement.prototype, 'value').set;
        setter.call(input, pair[0] + ':' + pair[1]);
        input.dispatchEvent(new Event('input', {bubbles: true}));
      });
    });
  }
  setInterval(hook, 300);
})();
"""


def send_click_script(ui, title: str, label: str, marker: str) -> None:
    """Make a click on a point of any plotly figure whose title holds `title` type "a:b" (the point's
    customdata[:2], else its y:x) into the text box `label`. viser's plotly element reports no clicks, so this
    small script is sent once, as viser sends plotly.min.js; the server reads the text with `integer_pair`,
    nothing else. `marker`: the property the script sets on each figure it hooks (a test finds it by it)."""
    from viser import _messages

    if not re.fullmatch(r"__wb[A-Za-z]+", marker):
        raise ValueError(f"marker {marker!r} must be a JavaScript property name __wbName")
    source = _CLICK_SCRIPT % {"label": repr(label), "title": repr(title), "marker": marker}
    ui.scene._websock_interface.queue_message(_messages.RunJavascriptMessage(source=source))


def integer_pair(text: str | None, digits: tuple[int, int] = (6, 7)) -> tuple[int, int] | None:
    """(a, b) of a text "a:b" of two whole numbers of at most `digits` digits each, or None."""
    match = re.fullmatch(rf"\s*(\d{{1,{digits[0]}}})\s*:\s*(\d{{1,{digits[1]}}})\s*", text or "")
    return None if match is None else (int(match.group(1)), int(match.group(2)))
