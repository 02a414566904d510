"""Online filters: the particle filter (with its pure-function core) and the UKF baseline."""
