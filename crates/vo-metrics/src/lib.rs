//! vo-metrics: trajectory I/O and the evaluation protocols of PROTOCOLS.md §7–8.
