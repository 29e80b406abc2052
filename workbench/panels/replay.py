"""Replay: the episode list, a timeline with play / pause, speed and single steps."""

from __future__ import annotations

import threading
import time

from workbench import inputs

TITLE = "Replay"
SPEEDS = ("0.25x", "0.5x", "1x", "2x")


class ReplayPanel:
    def __init__(self, ui):
        gui = ui.gui
        self.ui = ui
        labels = [info.label() for info in ui.episodes]
        self._by_label = {label: i for i, label in enumerate(labels)}
        self.episode = gui.add_dropdown("Episode", labels, initial_value=labels[0])
        self.info = gui.add_markdown("")
        self.frame = gui.add_slider(
            "Frame", min=0, max=max(1, ui.episodes[0].length - 1), step=1, initial_value=0
        )
        with gui.add_folder("Playback"):
            self.playing = gui.add_checkbox("Playing", False)
            self.playing.on_update(lambda _: ui.update_view(playing=bool(self.playing.value)))
            self.speed = gui.add_dropdown("Speed", SPEEDS, initial_value="1x")
            self.controls = inputs.Controls(speed=self.speed)
            self.step_buttons = gui.add_button_group("Step", ("◀ prev", "next ▶"))
        self.episode.on_update(lambda _: self._pick(self.episode.value))
        self.frame.on_update(lambda _: ui.set_frame(int(self.frame.value)))
        self.step_buttons.on_click(lambda ev: self.step(-1 if "prev" in ev.target.value else 1))
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._play, name="workbench-playback", daemon=True)
        self._thread.start()

    def _pick(self, label: str) -> None:
        e = self._by_label.get(label)
        if e is None:
            self.ui.notify(f"ignored episode {label!r}: not in the list")
            return
        if e != self.ui.view.episode:  # the dropdown also follows the view (on_frame): no second reset
            self.ui.select_episode(e)

    def step(self, delta: int) -> None:
        T = self.ui.episodes[self.ui.view.episode].length
        self.frame.value = int((self.ui.view.frame + delta) % T)

    def on_frame(self, ui) -> None:
        """The view moved elsewhere (a t-SNE click): the controls follow."""
        label = self.episode.options[ui.view.episode]
        if self.episode.value != label:
            self.episode.value = label
        if self.frame.value != ui.view.frame:
            self.frame.value = ui.view.frame

    def on_episode(self, ui) -> None:
        info = ui.episodes[ui.view.episode]
        word = {True: "success", False: "failure", None: "?"}
        policy = "" if info.policy_success is None else f" · policy: {word[info.policy_success]}"
        self.info.content = (
            f"**{info.task}** — “{info.instruction}”  \n"
            f"expert: {word[info.expert_success]}{policy} · perturbation: {info.perturbation} · {info.length} frames"
        )
        self.frame.max = max(1, info.length - 1)
        if self.frame.value != 0:
            self.frame.value = 0

    def _play(self) -> None:
        while not self._stop.is_set():
            text = self.controls.read(self.ui, "speed", "1x")
            if text != self.speed.value:  # a value the page never offered: told once, and reset
                self.speed.value = text
            speed = float(text.rstrip("x"))
            fps = min(
                30.0, self.ui.source.fps * speed / 4
            )  # suite episodes run at 80 Hz: a quarter is watchable
            if self.playing.value:
                self.step(1)
            time.sleep(1.0 / max(1.0, fps))

    def close(self) -> None:
        self._stop.set()


def build(ui) -> ReplayPanel:
    return ReplayPanel(ui)
