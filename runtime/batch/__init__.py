"""vo-batch: many videos through vo-run's pipeline, each into its own files, on a Dask cluster.

:mod:`.jobs` holds everything that needs no engine: finding the videos, naming their outputs,
running one video into vo-run's files with sessions already loaded, the resume markers and the
summary. :mod:`.dask_engine` spreads the jobs over Dask workers (the ``batch`` extra) and is only
imported when a batch runs, so the base install never needs Dask.
"""
