"""Metrics: trajectory error (`trajectory`), retrieval recall (`recall`) and loop detection (`loops`)."""
