//! Why a recording cannot be calibrated: each refusal has a kind and one line
//! that says what to record instead.

/// What kind of refusal (for callers and tests; the message is for people).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CalibErrorKind {
    /// Frames of different sizes, too few frames, or unknown positions.
    BadInput,
    /// Every frame was taken at one position: nothing turned.
    OnePosition,
    /// No two positions are 1 degree or more apart.
    SmallPans,
    /// Too few textured patches matched between the positions.
    TooLittleTexture,
    /// The least-squares fit did not settle, or left the range of real lenses.
    NotConverged,
    /// The fit settled but the frames leave f or k1 too uncertain.
    Undetermined,
}

impl CalibErrorKind {
    /// A snake_case code for logs and JSON.
    pub fn code(self) -> &'static str {
        match self {
            CalibErrorKind::BadInput => "bad_input",
            CalibErrorKind::OnePosition => "one_position",
            CalibErrorKind::SmallPans => "small_pans",
            CalibErrorKind::TooLittleTexture => "too_little_texture",
            CalibErrorKind::NotConverged => "not_converged",
            CalibErrorKind::Undetermined => "undetermined",
        }
    }
}

/// A refusal: its kind and the one-line message.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{message}")]
pub struct CalibError {
    kind: CalibErrorKind,
    message: String,
}

impl CalibError {
    pub fn new(kind: CalibErrorKind, message: impl Into<String>) -> CalibError {
        CalibError {
            kind,
            message: message.into(),
        }
    }

    pub fn kind(&self) -> CalibErrorKind {
        self.kind
    }
}
