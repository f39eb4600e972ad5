//! vo-models: the networks of PROTOCOLS.md §4 and the compositional re-estimation of §2.
