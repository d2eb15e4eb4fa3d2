"""Linear reference filters and smoothers: the textbook equations as plain, documented functions.

They are the ground truth for the equivalence tests (tests/test_reference_*.py check each against
FilterPy, scipy or the exact KF) and a user can call them directly. Plain numpy functions (small
dataclasses only for a point set and a fixed-lag window) that return new arrays and leave their
arguments alone, in float32 or float64 following the inputs. ``van_loan``, ``ud_kernels`` and
``chol_kernels`` are compiled instead (numba, ``cache=True``, no fastmath) and work in place on
preallocated arrays, for later use inside filter kernels. Shapes: state (n,), covariance (n, n),
measurement (m,), points, ensembles and particles as rows (N, n). Each module's docstring states
its equations.

=================  ==========================================================  ======================================
module             functions                                                   reference for / checked against
=================  ==========================================================  ======================================
``kf``             kf_predict, kf_update (Joseph), kf_filter                   FilterPy ``KalmanFilter``
``information``    info_predict, info_update, info_from_moments,               FilterPy ``InformationFilter``
                   moments_from_info
``sigma_points``   merwe_points, cubature_points, sigma_points,                FilterPy ``MerweScaledSigmaPoints``;
                   unscented_transform (central form for Wc₀ < 0),             CKF = UKF(α=1, β=0, κ=0)
                   cross_covariance
``ukf``            ukf_predict, ukf_update (UKF or CKF by point set)           ``UnscentedKalmanFilter``,
                                                                               ``CubatureKalmanFilter``
``srukf``          srukf_predict, srukf_update (Joseph-QR or downdate),        the UKF; ``SquareRootKalmanFilter``;
                   cholupdate, qr_lower                                        float32 stress case
``enkf``           enkf_init, enkf_predict (inflation), enkf_update            the KF within its Monte Carlo error
                   (perturbed obs), ensemble_moments
``pf``             pf_init, pf_predict, pf_update, pf_weight, pf_estimate,     the KF on a 1-D problem
                   systematic_resample, roughen, effective_sample_size,
                   gaussian_likelihood
``hinf``           hinf_step (Simon's n×n form, predictor form)                FilterPy ``HInfinityFilter``; KF at θ=0
``ud``             ud_factor, ud_to_cov, bierman_scalar, bierman_update,       the Joseph KF; float32 stress case
                   thornton_predict, ud_predict
``ud_kernels``     bierman_scalar_into, bierman_update_into, thornton_into     ``ud`` (compiled, in place)
``chol_kernels``   cholupdate_into                                             ``srukf.cholupdate`` (compiled)
``rts``            rts_smooth, urts_smooth                                     ``rts_smoother``,
                                                                               ``UnscentedKalmanFilter.rts_smoother``
``fixed_lag``      fixed_lag_step (online), fixed_lag_smooth (exact x̂ₖ|ₖ₊L)    the RTS of each window
``van_loan``       expm_into, van_loan_into (compiled), expm, van_loan          ``scipy.linalg.expm``
=================  ==========================================================  ======================================
"""
