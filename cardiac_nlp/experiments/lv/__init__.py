"""The left ventricle (thesis Papers II and III): contraction states in both spaces.

* :mod:`~.contraction` -- one contraction state: problem and reduced functional;
* :mod:`~.contraction_fullspace` -- the same as one Pyomo NLP over gamma and the state;
* :mod:`~.contraction_fit` -- a fit in either space;
* :mod:`~.discovery` -- model-discrepancy discovery on passive filling data (scar by segment, basal spring,
  fibre angle, loaded reference, atrial tension).
"""
