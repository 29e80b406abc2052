"""The Features tab (a TopK SAE trained from the workbench's records, saved in the session and loaded back, its
features' top frames and curves) and SAE steering in What if; on a real viser server with a real dataset and
the tiny checkpoints."""

import html
import json

import numpy as np
import pytest
import torch

from probes import sae as S
from tests.e2e import builders
from tests.e2e.builders import checkpoints, synthetic_dataset
from workbench import analysis, inputs
from workbench.panels import features, whatif

LENGTH = 6


@pytest.fixture(scope="module")
def ui(tmp_path_factory):
    root = tmp_path_factory.mktemp("features")
    data = synthetic_dataset(root / "data", episodes=3, length=LENGTH)
    guided, _ = checkpoints(root / "ckpt")
    wb = builders.open_workbench(data, [guided], root / "session")
    view = wb.attach(wb.server)  # the panels on the server's own handles: one view, driven without a browser
    assert view.wait_idle(120)
    yield view
    wb.close()
    wb.server.stop()


def note(ui) -> str:
    return html.unescape(ui.panels["status"].note.content)


def train(ui, **values) -> None:
    panel = ui.panels["features"]
    for name, value in values.items():
        getattr(panel, name).value = value
    panel.train.value = True  # the click: its handler runs here, the job on the queue
    assert ui.wait_idle(120)


def test_steering_is_disabled_until_an_sae_is_there(ui):
    panel = ui.panels["whatif"]
    for control in (panel.sae_feature, panel.steer, panel.steer_value):
        assert control.disabled and control.hint == whatif.NO_SAE
    panel.sae_feature.value = "3: crafted"  # a crafted page sets the disabled dropdown: the click is refused
    try:
        assert inputs.submit_checked(ui, "whatif", panel._read, panel._compute) is None
        assert f"SAE feature is disabled ({whatif.NO_SAE}); it cannot be set to '3: crafted'" in note(ui)
    finally:
        panel.sae_feature.value = "none"
        ui.notify("")


def test_training_writes_the_sae_into_the_session_and_a_second_open_loads_it(ui):
    panel, handle = ui.panels["features"], ui.models[0]
    train(ui, width=16, k=2, steps=100)
    loaded = panel.current
    # the skill place reads a layer the workbench records: no second extraction of what it analysed
    assert loaded.place == S.Place("skill", 5, (6, 7)) and 5 in handle.spec.layers
    folder = panel.model_folder() / "skill_w16_k2_steps100_seed0_ep3"
    assert loaded.folder == folder and (folder / S.SAE_FILE).is_file()
    assert folder.resolve().is_relative_to(ui.session.root.resolve())
    report = json.loads((folder / S.REPORT_FILE).read_text())
    ve = report["variance_explained"]["test"]
    content = panel.summary.content
    assert content.startswith(
        f"trained SAE skill.5 (width 16, k 2): variance explained **{ve:.3f}** held-out"
    )
    assert f"{report['fm_loss']['clean']:.4f} → {report['fm_loss']['sae']:.4f} with the SAE" in content
    assert f"dead features {report['dead']['training']} of 16" in content
    assert panel.path.value == str(folder.relative_to(ui.session.root))
    written = (folder / S.SAE_FILE).stat().st_mtime_ns
    weights = loaded.sae.W_dec.detach().clone()
    train(ui)  # the same inputs again: read back, not retrained
    assert panel.summary.content.startswith("loaded SAE skill.5 (width 16, k 2)")
    assert (folder / S.SAE_FILE).stat().st_mtime_ns == written
    assert torch.equal(panel.current.sae.W_dec, weights) and panel.current.report == report
    # the folder typed in the page (what the summary names) loads the same
    assert inputs.submit_checked(ui, "load", panel._read_load, panel._open) and ui.wait_idle(60)
    assert panel.summary.content.startswith("loaded SAE") and torch.equal(panel.current.sae.W_dec, weights)
    assert sorted(set(panel.current.acts.episode.tolist())) == [0, 1, 2]  # the episodes it was trained on


def test_an_sae_on_one_episode_is_refused_in_one_sentence(ui):
    panel = ui.panels["features"]
    loaded = panel.current
    try:
        train(ui, episodes=1)
    finally:
        panel.episodes.value = 3
    assert panel.summary.content.startswith("SAE on skill failed: a probe needs at least 2 episodes")
    assert "\n" not in panel.summary.content and panel.current is loaded  # the SAE shown stays


def test_features_are_ranked_by_label_correlation_with_their_top_frames(ui):
    panel = ui.panels["features"]
    loaded = panel.current
    scores = [features.score(loaded.report["features"][f])[0] for f in loaded.options.values()]
    assert scores == sorted(scores, reverse=True) and scores[0] > 0
    first, f = next(iter(loaded.options.items()))
    assert panel.feature.value == first and panel.shown() == f and not panel.feature.disabled
    assert first.startswith(f"{f}: ") and " r=" in first and "fires" in first
    top = loaded.report["features"][f]["top_frames"]
    shown = [image for image in panel.thumbs if image.visible]
    assert len(shown) == len(top) > 0
    episode = ui.episode(top[0]["episode"])
    np.testing.assert_array_equal(shown[0].image, episode.cameras["front"][top[0]["frame"]])  # 56 px: as is
    assert shown[0].label.startswith(f"#1: episode {top[0]['episode']} frame {top[0]['frame']} (")


def test_the_activation_curve_is_the_features_over_the_episode_and_its_marker_follows(ui):
    panel, handle = ui.panels["features"], ui.models[0]
    loaded = panel.current
    ui.go_to(1, 2)
    f = panel.shown()
    fig = panel.plot.figure
    acts = S.collect(
        handle.model, handle.frames, ui.session, loaded.place, spec=handle.spec
    )  # from the cache
    np.testing.assert_array_equal(np.asarray(fig.data[0].y), S.episode_activation(loaded.sae, acts, 1, f))
    assert fig.layout.title.text.startswith(f"feature {f} over episode 1")
    for t in (4, 0):
        ui.set_frame(t)
        assert panel.plot.figure.layout.shapes[0].x0 == panel.plot.figure.layout.shapes[0].x1 == t
    assert panel.plot.figure is fig  # moved, not rebuilt
    second = list(loaded.options)[1]
    panel.feature.value = second  # another feature: its own curve
    y = S.episode_activation(loaded.sae, acts, 1, loaded.options[second])
    np.testing.assert_array_equal(np.asarray(panel.plot.figure.data[0].y), y)
    panel.feature.value = list(loaded.options)[0]


def test_a_top_frame_button_moves_the_view_there(ui):
    panel = ui.panels["features"]
    ui.go_to(0, 0)
    top = panel.current.report["features"][panel.shown()]["top_frames"]
    for i in (len(top) - 1, 0):
        panel.go.value = f"#{i + 1}"
        assert (ui.view.episode, ui.view.frame) == (top[i]["episode"], top[i]["frame"])


def test_steering_by_zero_leaves_the_chunk_and_a_large_add_is_saes_what_if(ui):
    panel, handle, loaded = ui.panels["whatif"], ui.models[0], ui.panels["features"].current
    option, f = next(iter(loaded.options.items()))
    assert not panel.sae_feature.disabled and panel.sae_feature.options == ("none", *loaded.options)
    ui.go_to(0, 3)
    panel.sae_feature.value = option
    chunks = {}
    try:
        for value in (0.0, 50.0):
            panel.steer_value.value = value
            assert inputs.submit_checked(ui, "whatif", panel._read, panel._compute) and ui.wait_idle(60)
            assert panel.result.content.startswith(
                f"frame 3, edits: SAE feature {f} add {value:g} (skill.5)  \n"
            )
            data = panel.plot.figure.data
            chunks[value] = [np.stack([np.asarray(d.y) for d in data[i::2]], 1) for i in (0, 1)]
    finally:
        panel.sae_feature.value, panel.steer_value.value = "none", 1.0
    original, edited = chunks[0.0]
    np.testing.assert_array_equal(edited, original)  # a zero shift is no edit, bit for bit
    steered = S.what_if(handle.model, handle.frames, 0, [3], loaded.sae, loaded.place, f, add=50.0)
    dims = original.shape[1]
    np.testing.assert_array_equal(chunks[50.0][0], steered["original"][0, :, :dims])
    np.testing.assert_array_equal(chunks[50.0][1], steered["steered"][0, :, :dims])
    assert np.abs(chunks[50.0][1] - original).max() > 1e-3
    np.testing.assert_array_equal(analysis.sample(handle, 0, [3])[0, :, :dims], original)


def test_a_crafted_feature_or_a_folder_outside_the_session_is_one_sentence(ui):
    panel, steer = ui.panels["features"], ui.panels["whatif"]
    shown, f, fig = panel.feature.value, panel.shown(), panel.plot.figure
    try:
        panel.feature.value = "99: crafted"
        assert note(ui).startswith("⚠ Feature = '99: crafted' is not a value this page offers (one of ")
        assert panel.shown() == f and panel.plot.figure is fig  # the feature on screen stays
        steer.sae_feature.value = "99: crafted"
        assert inputs.submit_checked(ui, "whatif", steer._read, steer._compute) is None
        assert "SAE feature = '99: crafted' is not a value this page offers" in note(ui)
        assert note(ui).endswith("; nothing was run")
        panel.go.value = "#99"
        assert note(ui) == "⚠ Go to top frame = '#99' is not a button of this page"
        for name in ("../outside", "/tmp", "sae/../../x"):
            panel.path.value = name
            assert inputs.submit_checked(ui, "load", panel._read_load, panel._open) is None
            assert f"{name!r} is not a name inside {ui.session.root.resolve()}" in note(ui)
            assert "\n" not in note(ui) and "Traceback" not in note(ui)
        panel.path.value = "results"  # inside the session, but not this checkpoint's SAEs on this dataset
        assert inputs.submit_checked(ui, "load", panel._read_load, panel._open) is None
        assert (
            "SAE folder 'results' is not one of this checkpoint's SAEs on this dataset; load one under sae/"
            in (note(ui))
        )
        empty = str(panel.model_folder().relative_to(ui.session.root) / "empty")
        panel.path.value = empty
        assert inputs.submit_checked(ui, "load", panel._read_load, panel._open) is None
        assert f"SAE folder {empty!r} holds no sae.safetensors and sae.json" in note(ui)
        panel.k.value = 32  # k over the width: said before anything runs
        assert inputs.submit_checked(ui, "sae", panel._read_train, panel._open) is None
        assert "SAE k 32 must be at most SAE width 16; lower k or widen the SAE; nothing was run" in note(ui)
    finally:
        panel.feature.value, steer.sae_feature.value, panel.k.value = shown, "none", 2
        ui.notify("")
