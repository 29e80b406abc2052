"""What the panels say beside their main content: the camera images' colour bars and size, the skill timeline's
frame marker, the export panel's folders and paths, the what-if edits' parameters; on a real viser server with a
real dataset and real checkpoints."""

import dataclasses
import re

import numpy as np
import pytest

from guidedvla.capture import ControlOff, ScaleHeads
from tests.e2e import builders
from tests.e2e.builders import checkpoints, synthetic_dataset
from workbench import inputs, overlay, render
from workbench.panels import cameras, whatif
from workbench.panels import export as export_panel

LENGTH = 6


@pytest.fixture(scope="module")
def ui(tmp_path_factory):
    root = tmp_path_factory.mktemp("details")
    data = synthetic_dataset(root / "data", episodes=2, length=LENGTH)
    guided, pi0 = checkpoints(root / "ckpt")
    wb = builders.open_workbench(data, [guided, pi0], root / "session")
    server = wb.server
    view = wb.attach(server)  # the panels on the server's own handles: one view, driven without a browser
    assert view.wait_idle(120)
    yield view
    wb.close()
    server.stop()


def test_each_camera_image_has_a_colour_bar_with_the_values_of_the_scale_applied(ui):
    panel, lut = ui.panels["cameras"], overlay.colormap_lut(ui.view.colormap)
    ui.set_frame(2)
    strips = {}
    try:
        for mode in ("frame", "absolute"):
            ui.update_view(normalise=mode)
            for cam, image in enumerate(panel.images):
                (bar,) = panel.bars[cam]
                heat = ui.renderer.heat(0, cam, ui.view)
                lo, hi = (float(heat.min()), float(heat.max())) if mode == "frame" else (0.0, 4.0)
                assert bar.drawn and (bar.lo, bar.hi) == pytest.approx((lo, hi))
                assert [v for v, _ in bar.ticks] == pytest.approx(np.linspace(lo, hi, 5))
                assert ("this frame's min to max" if mode == "frame" else "absolute") in bar.caption
                # the bar is drawn into the image, under the frame: the colormap from end to end
                shown = image.image
                tile = shown.shape[0] - overlay.BAR_HEIGHT
                assert shown.shape[1] == tile >= render.DISPLAY_SIZE - 56  # 56 px frames: 6 x 56 = 336
                np.testing.assert_array_equal(shown[tile + 20, 6], lut[0])
                np.testing.assert_array_equal(shown[tile + 20, tile - 7], lut[255])
                strips[mode, cam] = shown[tile:].copy()
        assert not np.array_equal(strips["frame", 0], strips["absolute", 0])  # other tick values drawn
        ui.update_view(show_overlay=False)
        assert not panel.bars[0][0].drawn and panel.bars[0][0].caption == "overlay off"
    finally:
        ui.update_view(normalise="frame", show_overlay=True)


def test_compared_checkpoints_fit_side_by_side_each_with_its_own_bar(ui):
    panel = ui.panels["cameras"]
    assert panel.width == cameras.SINGLE_WIDTH
    try:
        ui.update_view(compare=True)
        image = panel.images[0].image
        assert (
            panel.width == cameras.COMPARE_WIDTH and image.shape[1] <= cameras.COMPARE_WIDTH - cameras.MARGIN
        )
        primary, compared = panel.bars[0]
        for m, bar in enumerate((primary, compared)):
            heat = ui.renderer.heat(m, 0, ui.view)
            assert (bar.lo, bar.hi) == pytest.approx((heat.min(), heat.max()))
        assert (primary.lo, primary.hi) != (compared.lo, compared.hi)  # each is stretched to its own range
    finally:
        ui.update_view(compare=False)
    assert panel.width == cameras.SINGLE_WIDTH


def test_the_render_cache_stays_within_its_byte_bound(ui, monkeypatch):
    renderer = render.Renderer(ui.wb)
    one = renderer.display(0, 0, ui.view).image.nbytes
    monkeypatch.setattr(render, "RENDER_CACHE_BYTES", 3 * one)
    for t in range(LENGTH):
        renderer.display(0, 0, dataclasses.replace(ui.view, frame=t))
    assert renderer._bytes <= 3 * one and len(renderer._images) == 3


def test_the_skill_timeline_marks_the_frame_on_screen_and_moves_the_marker_only(ui):
    panel = ui.panels["skill"]
    ui.set_frame(1)
    fig = panel.plot.figure
    heat = fig.data[0]
    assert len(fig.layout.shapes) == 1 and fig.layout.shapes[0].x0 == fig.layout.shapes[0].x1 == 1
    for t in (4, 2):
        ui.set_frame(t)
        assert panel.plot.figure.layout.shapes[0].x0 == panel.plot.figure.layout.shapes[0].x1 == t
    assert panel.plot.figure is fig and panel.plot.figure.data[0] is heat  # moved, not rebuilt
    try:
        ui.update_view(step=3)  # a rebuilt timeline keeps the marker where the frame is
        assert panel.plot.figure is not fig and panel.plot.figure.layout.shapes[0].x0 == 2
    finally:
        ui.update_view(step=0)


def test_an_export_name_error_names_the_sessions_real_folders(ui):
    panel, note = ui.panels["export"], ui.panels["status"].note
    root = ui.session.root.resolve()
    panel.name.value = "../elsewhere"
    try:
        assert inputs.submit_checked(ui, "export", panel._target, panel._rrd) is None
        assert "must be a plain file name" in note.content
        assert f"{root / 'recordings'} and {root / 'figures'}" in note.content
    finally:
        panel.name.value = ""
        ui.notify("")


def _text(markdown: str) -> str:
    """What the page shows of `export_panel.code` markdown: the escapes and break points gone."""
    return re.sub(r"\\(.)", r"\1", markdown.replace("<wbr>", "").replace("<code>", "").replace("</code>", ""))


def test_the_export_result_shows_the_file_name_and_its_whole_folder(ui):
    panel = ui.panels["export"]
    panel.name.value = "my_run"
    try:
        assert inputs.submit_checked(ui, "export", panel._target, panel._rrd)
        assert ui.wait_idle(120)
    finally:
        panel.name.value = ""
    first, second = panel.result.content.split("  \n")
    assert "rrd verify: OK" in first and _text(first).startswith("wrote my_run.rrd (")
    folder = (ui.session.root / "recordings").resolve()
    assert _text(second) == f"in {folder}" and second.count("/<wbr>") == len(folder.parts) - 1


def test_a_name_shown_as_code_is_text_and_breaks_only_after_slashes():
    name = "/tmp/<img src=x onerror=alert(1)>/*a*_`b`&amp;"
    shown = export_panel.code(name)
    # what markdown and HTML read as markup (the unescaped characters outside the code's own tags): nothing
    markup = re.sub(r"</?code>|<wbr>", "", re.sub(r"\\.", "", shown))
    assert not re.search(r"[^\w\s/]", markup), markup
    assert _text(shown) == name and shown.count("/<wbr>") == name.count("/")


def test_a_what_if_result_names_each_edit_with_its_parameters(ui):
    panel, handle = ui.panels["whatif"], ui.models[0]
    controls = [(panel.zero, "object"), (panel.clamp, True), (panel.alpha, 0.5), (panel.delta, 0.25)]
    controls.append((panel.control_off, True))
    initial = [(control, control.value) for control, _ in controls]
    try:
        for control, value in controls:
            control.value = value
        ui.set_frame(3)
        assert inputs.submit_checked(ui, "whatif", panel._read, panel._compute)
        assert ui.wait_idle(60)
    finally:
        for control, value in initial:
            control.value = value
    layers = ",".join(map(str, handle.layers))
    assert panel.result.content.startswith(
        f"frame 3, edits: ScaleHeads ×0 (object heads, layers {layers}); ClampObjectMass α=0.50 (object heads); "
        "MixDepth δ=0.25; ControlOff  \n"
    )
    half = ScaleHeads(heads=[4, 5], scale=0.5, path="branch")
    assert whatif.describe(half) == "ScaleHeads ×0.5 (heads 4,5, branch path)"
    assert whatif.describe(ControlOff(layers=[2])) == "ControlOff (layers 2)"
