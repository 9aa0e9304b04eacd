//! The typed records flowret writes beside its tables (JSON summaries) and the manifest's rows,
//! each with one home: the stage that writes a record and every reader share its type and its
//! reader.

pub mod manifest;
pub mod policy;
pub mod retrieval;
