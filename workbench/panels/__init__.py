"""Each panel of the workbench is built by its own small module against one client's `ClientView`."""

from __future__ import annotations


def build_all(ui) -> None:
    """Build every panel in page order: status and camera images above the tabs, then one tab per task."""
    from workbench.panels import (
        attribution,
        cameras,
        compare,
        export,
        features,
        heads,
        headscan,
        jobs,
        replay,
        scene,
        skill,
        status,
        sweep,
        tsne,
        whatif,
    )

    ui.panels["status"] = status.StatusPanel(ui)
    ui.panels["cameras"] = cameras.CamerasPanel(ui)
    # the first frame goes out before the tabs: their plotly figures make the browser evaluate plotly.min.js
    # (3-4 s of its main thread in headless Chromium), which would otherwise come before the first image
    ui.render()
    ui.flush_first_frame()
    tabs = ui.gui.add_tab_group()
    for name, module in [
        ("replay", replay),
        ("heads", heads),
        ("scene", scene),
        ("skill", skill),
        ("tsne", tsne),
        ("whatif", whatif),
        ("headscan", headscan),
        ("attribution", attribution),
        ("features", features),
        ("compare", compare),
        ("sweep", sweep),
        ("export", export),
        ("jobs", jobs),
    ]:
        with tabs.add_tab(module.TITLE):
            ui.panels[name] = module.build(ui)
