"""Overlay controls: head group, head, guided layer, denoising step, colormap, opacity, mask outline."""

from __future__ import annotations

from workbench.overlay import COLORMAPS

TITLE = "Heads"


class HeadsPanel:
    def __init__(self, ui):
        gui = ui.gui
        handle = ui.models[0]
        num_steps = handle.model.config.num_steps
        self.group = gui.add_dropdown("Head group", handle.groups, initial_value=ui.view.group)
        self.head = gui.add_dropdown("Head", self._head_options(ui, ui.view.group), initial_value="mean")
        self.layer = gui.add_dropdown(
            "Layer", ["mean"] + [str(layer) for layer in handle.layers], initial_value="mean"
        )
        self.step = gui.add_slider(
            "Denoising step",
            min=0,
            max=max(1, num_steps - 1),
            step=1,
            initial_value=0,
            hint="0 is t=1 (pure noise); the last step is closest to the action",
        )
        self.colormap = gui.add_dropdown("Colormap", COLORMAPS, initial_value=ui.view.colormap)
        self.opacity = gui.add_slider("Opacity", min=0.0, max=1.0, step=0.05, initial_value=ui.view.opacity)
        self.normalise = gui.add_dropdown("Scale", ("frame", "absolute"), initial_value="frame")
        self.show_overlay = gui.add_checkbox("Attention overlay", True)
        self.no_masks = handle.missing.get("object")  # attention overlays need none: only the outline does
        self.show_mask = gui.add_checkbox(
            "Object mask outline",
            self.no_masks is None,
            disabled=self.no_masks is not None,
            hint=f"needs object masks: {self.no_masks}" if self.no_masks else None,
        )
        self.legend = gui.add_markdown("")

        def on_group(_):
            group = self.group.value
            ui.update_view(group=group, head="mean")  # refuses (with a note) a group the page did not offer
            if ui.view.group != group:
                return
            self.head.options = self._head_options(ui, group)
            self.head.value = "mean"
            self._legend(ui)

        self.group.on_update(on_group)
        self.head.on_update(lambda _: ui.update_view(head=self.head.value))
        self.layer.on_update(lambda _: ui.update_view(layer=self.layer.value))
        self.step.on_update(lambda _: ui.update_view(step=int(self.step.value)))
        self.colormap.on_update(lambda _: ui.update_view(colormap=self.colormap.value))
        self.opacity.on_update(lambda _: ui.update_view(opacity=float(self.opacity.value)))
        self.normalise.on_update(lambda _: ui.update_view(normalise=self.normalise.value))
        self.show_overlay.on_update(lambda _: ui.update_view(show_overlay=self.show_overlay.value))
        self.show_mask.on_update(lambda _: ui.update_view(show_mask=self.show_mask.value))
        self._legend(ui)

    @staticmethod
    def _head_options(ui, group: str) -> list[str]:
        return ["mean"] + [str(h) for h in ui.models[0].heads(group)]

    def _legend(self, ui) -> None:
        group = self.group.value
        heads = list(ui.models[0].heads(group))
        where = (
            "depth tokens of the front camera, mapped back to its pixels"
            if group == "depth" and ui.models[0].model.guidance.uses_depth
            else "image patches of each camera"
        )
        outline = f"  \nno mask outline: {self.no_masks}" if self.no_masks else ""
        what = f"mean attention of the action queries over the {where}"
        self.legend.content = f"{group} heads {heads}: {what}.{outline}"


def build(ui) -> HeadsPanel:
    return HeadsPanel(ui)
