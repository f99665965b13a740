"""The left ventricle (thesis Papers II and III): data, forward model and the estimation problems.

* :mod:`~.data` -- strain and pressure/volume CSV files, :class:`~.data.LVMeasurements`;
* :mod:`~.model` -- geometry (generated or read), fibres, AHA segments, the mechanics problem;
* :mod:`~.contraction` -- one contraction point (Paper II eq. 3.16): model, misfit and the reduced
  functional with its adjoint gradient and 52-residual Gauss-Newton matrix, regional or global gamma;
* :mod:`~.contraction_fullspace` -- the same as one Pyomo NLP over gamma and the state;
* :mod:`~.contraction_fit` -- one contraction point in either space;
* :mod:`~.contraction_passive` -- a, a_f from the atrial-systole points (eq. 3.15);
* :mod:`~.contraction_assimilation` -- the multi-point workflow (elasticity, then gamma per point, warm
  started, checkpointed);
* :mod:`~.contraction_synthetic` -- Paper II synthetic cycles (apex-to-base wave, dyssynchronous) with the
  Table 3.1 noise model;
* :mod:`~.contraction_errors` -- eqs. 3.17-3.21; :mod:`~.contraction_selection` -- alpha/lambda sweeps and
  L-corners; :mod:`~.contraction_figures` -- Figs. 3.3, 3.5-3.7, 3.9 and gamma bull's-eyes;
* :mod:`~.discovery` -- model-discrepancy discovery on passive filling data (scar by segment, basal spring,
  fibre angle, loaded reference, atrial tension).
"""
