import logging
import threading

from intus.app.panels.log_panel import LogPanel


def test_log_panel_shows_engine_and_app_records_from_any_thread_errors_in_red(qtbot):
    panel = LogPanel()
    qtbot.addWidget(panel)
    try:
        logging.getLogger("intus.engine.io").info("read 12 files")
        t = threading.Thread(target=lambda: logging.getLogger("intus.app.jobs").error("it broke"))
        t.start()
        t.join()
        logging.getLogger("somebody.else").error("not ours")
        qtbot.waitUntil(lambda: len(panel.lines) >= 2, timeout=3000)
        texts = [t for _, t in panel.lines]
        assert any("read 12 files" in t for t in texts) and any("it broke" in t for t in texts)
        assert not any("not ours" in t for t in texts)
        html = panel.text.document().toHtml()
        assert "#e04040" in html  # the error line is red
    finally:
        panel.detach()
    logging.getLogger("intus.engine").info("after detach")
    qtbot.wait(20)
    assert not any("after detach" in t for _, t in panel.lines)
