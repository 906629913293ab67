//! Figures for reports: drawing primitives rendered to PNG and SVG ([`figure`]), the chart
//! types the reports use ([`charts`]) and a t-SNE embedding for descriptor plots ([`tsne`]).

pub mod charts;
pub mod figure;
pub mod tsne;

pub use figure::Figure;
