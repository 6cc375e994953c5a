//! Steering (Hullin et al. 2010, §5): the PCA basis from the dense angles, the choice of the few pairs to measure elsewhere, and the reconstruction of every pair from them.

pub mod choose_angles;
pub mod pca;
pub mod reconstruct;
pub mod select_pairs;
