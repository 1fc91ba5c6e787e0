"""The calibration half: trips of each period fitted into per-edge travel-time factors.

Stages, in the order data flows: :mod:`.periods` -> :mod:`.fitting` (jobs over :mod:`.methods`,
:mod:`.rsm` with :mod:`.rsm_huber`, :mod:`.rsm_window` and :mod:`.rsm_choice`, and
:mod:`.solvers`, on :mod:`.problem`) -> :mod:`.evaluation` -> :mod:`.outputs`
and :mod:`.plots`; :mod:`.pipeline` runs them, with the parameters of :mod:`.config`.
"""
