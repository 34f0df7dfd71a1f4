"""System identification: swept-sine data to the continuous-time model of eq 4.

* :mod:`~piezoctl.identify.frf`: H1 and coherence from a :class:`Recording`;
* :mod:`~piezoctl.identify.fit`: Levy, Sanathanan-Koerner, then nonlinear least
  squares against the exact ZOH equivalent, with standard errors;
* :mod:`~piezoctl.identify.model`: transfer-function models, their exact sampled
  form (fractional input delay included) and MATLAB's fit percentage;
* :mod:`~piezoctl.identify.pipeline`: recording → :class:`Identification`;
* :mod:`~piezoctl.identify.datafile`: reading
  recordings (HDF5, CSV, .mat); the run folder is written by
  :mod:`piezoctl.experiment.identify_files`.
"""
