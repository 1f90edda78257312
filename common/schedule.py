"""The scoring schedule every service agrees on."""

SCORE_EVERY_TICKS = 11
"""The predictor scores the telemetry of every control tick k with k % 11 == 0 (90.9 Hz at the
1 kHz control rate: three scores per 33-ms sample of the shipped models, so a force leaving the
tolerance is seen up to 22 ms sooner than at the paper's 30 Hz); the lockstep sim waits for a
decision at those ticks, and the supervisor's threshold is calibrated for scores that far apart.
The default of ``PredictorConfig.score_every_ticks`` and of the supervisor's
``[supervisor.detector] score_every_ticks`` (``comply.toml``)."""
