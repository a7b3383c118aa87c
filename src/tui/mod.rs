//! The terminal labeler (issue 3).
