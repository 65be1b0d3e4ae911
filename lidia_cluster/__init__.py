"""LIDIA on a Dask cluster: sweeps of poses × light sets (:func:`lidia_core.sweep`) submitted to
``dask.distributed`` (the optional extra ``pip install -e ".[cluster]"``, loaded only when used).

    from lidia_cluster import sweep_on_cluster

Each task is one :class:`lidia_core.sweep.Block` (about a second of work); its rows are the very bits the same
block gives in-process. The map reaches each worker once: read from a store the workers share
(:class:`StoreMapRef`), or scattered to every worker before the tasks start.
"""

from lidia_cluster.dask_sweep import ClusterError, ClusterUnavailable, StoreMapRef, connect, sweep_on_cluster

__all__ = ["ClusterError", "ClusterUnavailable", "StoreMapRef", "connect", "sweep_on_cluster"]
