"""Phase 2 of the paper (section 3): motion intention.

vehicle (the MAV model: static part and FOPDT), kalman (the filters and the fallback), identify (fitting
a model to a flight), sync (the log-to-video time offset).
"""
