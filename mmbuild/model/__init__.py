"""The morphable model: Procrustes, PCA with missing data, the model object, fitting,
export, evaluation and morphing.
"""
