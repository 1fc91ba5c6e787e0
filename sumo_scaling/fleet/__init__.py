"""The fleet half: an AMoD taxi fleet driven in libsumo on (calibrated) edge times.

:mod:`.requests` (from trips, :mod:`.demand` to scale them) -> :mod:`.simulation`, whose operator
is :mod:`.operator` (candidates, assignment, profit), :mod:`.dispatcher` and :mod:`.rebalancer`
over :mod:`.ledger`, on :mod:`.sumo`'s libsumo calls -> :mod:`.kpis`; :mod:`.replay` checks the
driven times and :mod:`.sweep` runs fleet sizes x networks.
"""
