"""The left ventricle (thesis Papers II and III).

Shared: :mod:`~.data` (strain, pressure/volume and scar-fraction CSVs), :mod:`~.model` (geometry, fibres,
segments, the forward model).

Paper II, contraction states in both spaces:

* :mod:`~.contraction` -- one contraction state: problem and reduced functional;
* :mod:`~.contraction_fullspace` -- the same as one Pyomo NLP over gamma and the state;
* :mod:`~.contraction_fit` -- a fit in either space;
* :mod:`~.discovery` -- model-discrepancy discovery on passive filling data (scar by segment, basal spring,
  fibre angle, loaded reference, atrial tension).

Paper III, heterogeneous stiffness and the unloaded geometry:

* :mod:`~.stiffness` -- the data (eq. 4.5), smoothing (eq. 4.6) and reduced functional of the four P1 fields;
* :mod:`~.unloading` -- Algorithm 2: backward displacement, fibre push-forward, inversion-safe updates;
* :mod:`~.lcurve` -- the L-corner of the smoothing weight;
* :mod:`~.stiffness_synthetic` -- the synthetic cases (homogeneous §4.3.1, a scar);
* :mod:`~.stiffness_fit` -- the workflow of ``lv fit-stiffness`` (starts, lam, post-processing, truth);
* :mod:`~.equibiaxial`, :mod:`~.klotz` -- analytic equibiaxial stresses, the Klotz EDPVR;
* :mod:`~.stiffness_figures` -- Figs. 4.5-4.11.
"""
