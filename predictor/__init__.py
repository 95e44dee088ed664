"""The LSTM-ARIMA endpoint predictor (paper Section III-A, Algorithm 1; shared/spec/predictor.md).

Public entry points:
  * ``predictor.service.main(argv)``: `risnoma predictor [...]` (the service) and
    `risnoma predictor report [...]`; ``predictor.service.serve(Args, stop_event)`` in-process
    (``Args``: the common role flags plus ``PredictorConfig``, the `[predictor]` table).
  * ``predictor.endpoints.endpoints_to_tensordict(msg, cell)``: a decoded ``Endpoints`` message
    as tensors (start/goal in metres and cells), for actors and the evaluator.
  * ``predictor.model.fit(history, ModelConfig, seed)`` -> ``Predictor`` (``evaluate``,
    ``candidates``, ``report``); ``predictor.store.save/load``; ``predictor.snap.snap``.

Submodules are imported on use, so importing this package is cheap.
"""
