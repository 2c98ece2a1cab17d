"""Open-loop evaluation of a trained AnchorVLA run: metrics (numpy), comfort, report, driver."""
