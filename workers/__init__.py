"""Background execution of training runs: queue consumer, local worker supervisor, Ray backend.

Workers adapt the algorithms' progress/checkpoint callbacks to the store; the algorithms
themselves never import the store or FastAPI.
"""
