from intus.app.dialogs import SeriesDialog


def test_series_dialog_lists_series_and_preselects_the_largest(qtbot):
    summaries = [
        {"uid": "1.1", "number": 1, "description": "localizer", "modality": "MR", "files": 3, "frames": 3,
         "size": [256, 256]},
        {"uid": "1.2", "number": 2, "description": "T1 whole body", "modality": "MR", "files": 300,
         "frames": 300, "size": [512, 512]},
    ]
    dlg = SeriesDialog("/data/subject1", summaries)
    qtbot.addWidget(dlg)
    assert dlg.table.rowCount() == 2
    assert dlg.table.item(1, 1).text() == "T1 whole body" and dlg.table.item(1, 5).text() == "512 x 512"
    assert dlg.selected_uid() == "1.2"
    dlg.table.selectRow(0)
    assert dlg.selected_uid() == "1.1"
