"""The whole-video side of a run: the analysis pass (``measure``) and the plan of named steps (``plan``)."""
