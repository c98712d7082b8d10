"""Batches: worker processes, the Dask executor, the incremental cache, and the batch itself.
"""
