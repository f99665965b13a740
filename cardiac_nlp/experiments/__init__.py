"""Experiments: simple-shear cubes (Paper I, :mod:`.shear`) and the left ventricle (Papers II and III, :mod:`.lv`).

Each problem lives in one folder with its data, forward model, misfit, reduced functional and full-space
block; the optimisation machinery they plug into is :mod:`cardiac_nlp.nlp`.
"""
