"""Two-stage AnchorVLA training (stage 1 DAAR + LM, stage 2 frozen backbone + DARF)."""
