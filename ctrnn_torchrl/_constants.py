"""The task's fixed numbers, defined once: the control period and the trial length of the paper's swing-up (Sec. 3)."""

#: Seconds per control step (20 Hz).
CONTROL_PERIOD = 0.05
#: Control steps per trial: 6 s.
TRIAL_STEPS = 120
