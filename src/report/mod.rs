//! Figures and reports: PNG charts drawn without a plotting library ([`plot`]).

pub mod plot;
