//! Deployment: a trained model as a bundle that carries what its next continual step needs
//! ([`bundle`], [`remembered`], made from a results cell by [`export`]), and that step, a
//! robot's recording of a new site learnt without forgetting the old ones ([`adapt`]).

pub mod adapt;
pub mod bundle;
pub mod export;
pub mod remembered;
