"""Phase 2 of the paper (section 3): motion intention.

vehicle (the MAV model: static part and FOPDT), kalman (the filters), fallback (the blend of the commanded
and no-input filters), replay (a recorded filter's likelihood under other noise), horizon (level or follow),
identify (fitting a model to a flight), sync (the log-to-video time offset).
"""
