"""Each panel of the workbench is built by its own small module against the `Workbench` state owner."""

from __future__ import annotations


def build_all(wb) -> None:
    """Build every panel in page order: status and camera images above the tabs, then one tab per task."""
    from workbench.panels import (
        cameras,
        compare,
        export,
        heads,
        replay,
        scene,
        skill,
        status,
        sweep,
        tsne,
        whatif,
    )

    wb.panels["status"] = status.StatusPanel(wb)
    wb.panels["cameras"] = cameras.CamerasPanel(wb)
    tabs = wb.server.gui.add_tab_group()
    for name, module in [
        ("replay", replay),
        ("heads", heads),
        ("scene", scene),
        ("skill", skill),
        ("tsne", tsne),
        ("whatif", whatif),
        ("compare", compare),
        ("sweep", sweep),
        ("export", export),
    ]:
        with tabs.add_tab(module.TITLE):
            wb.panels[name] = module.build(wb)
