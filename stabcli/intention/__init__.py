"""Phase 2 of the paper (section 3): motion intention.

vehicle (the MAV model: static part and FOPDT), model_choice (which model a run uses: ``--model``,
``--map``), kalman (the filters and the fallback), identify (fitting a model to a flight), auto
(``--model auto``), sync (the log-to-video time offset).
"""
