//! `mmsim bench`: measurements, printed as Markdown tables or JSON.

pub mod transport;
