"""Phase 2 of the paper (section 3): motion intention.

vehicle (the MAV model: static part and FOPDT), model_choice (which model a run uses: ``--model``,
``--map``), state_space (the channels' models), kalman (the filters), lookahead (their smoothing with the frames
that follow), fallback (the blend of the commanded and no-input filters), replay (a
recorded filter's likelihood under other noise), horizon (level or follow), noise (the jitter levels and
the model noise), tuning (the first pass's choice of both), identify (fitting a model to a flight), auto
(``--model auto``), sync (the log-to-video time offset).
"""
