"""The error-state Kalman filter (22- and 15-state layouts) and its iterated update (``--filter iekf``)."""
