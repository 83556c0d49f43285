"""Studies over many runs: the minimum safe travel time T* (``tstar``) and Monte Carlo statistics on a local
process pool or a Dask cluster (``montecarlo``)."""
