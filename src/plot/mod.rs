//! Figures for reports: the chart types the reports use ([`charts`], drawn with `plotters`),
//! a figure's rendering to PNG and SVG in an embedded DejaVu Sans ([`figure`]), and a t-SNE
//! embedding for descriptor plots ([`tsne`]).

pub mod charts;
pub mod figure;
pub mod style;
pub mod tsne;

pub use figure::Figure;
