"""Decision models: turn a run's stored weights into values over states, one module per kind."""
