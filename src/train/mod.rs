//! Training, evaluation and prediction with tch (feature `train`).
