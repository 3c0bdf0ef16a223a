//! The HTTP server (axum). Validates and enqueues; the engine does the work.
