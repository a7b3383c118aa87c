//! Keys -> actions. One table, [`KEYS`], both maps key events and renders the help screen, the
//! status-line hints and the key table in docs/labeling.md, so they cannot drift apart.

use crossterm::event::{KeyCode, KeyEvent, KeyEventKind, KeyModifiers};

use crate::labels::format::{Answer, Ordinal};

/// What the annotator asked for. Keys produce these; `app::State::update` consumes them.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Action {
    /// Label the pair on screen (or re-label the reviewed one).
    Answer(Answer),
    /// Retract this session's latest effective label; its pair comes back on screen.
    Undo,
    /// Step back through this session's labels (review).
    Back,
    /// Step forward through this session's labels, and on to the next new pair.
    Forward,
    ToggleLoupe,
    ToggleHelp,
    Quit,
}

/// One row of the key table.
pub struct Binding {
    pub keys: &'static [KeyCode],
    /// How the keys are written in help and docs.
    pub label: &'static str,
    /// A shorter form for the status line, if the binding belongs there.
    pub hint: Option<&'static str>,
    pub action: Action,
    pub help: &'static str,
}

const A_MORE: Action = Action::Answer(Answer::Ordinal(Ordinal::AMore));
const B_MORE: Action = Action::Answer(Answer::Ordinal(Ordinal::BMore));
const EQUAL: Action = Action::Answer(Answer::Ordinal(Ordinal::Equal));

/// The key table.
pub const KEYS: &[Binding] = &[
    Binding {
        keys: &[KeyCode::Left, KeyCode::Char('a')],
        label: "Left, a",
        hint: Some("←/a A"),
        action: A_MORE,
        help: "A is more traversable (t = -1)",
    },
    Binding {
        keys: &[KeyCode::Right, KeyCode::Char('d')],
        label: "Right, d",
        hint: Some("→/d B"),
        action: B_MORE,
        help: "B is more traversable (t = 1)",
    },
    Binding {
        keys: &[KeyCode::Down, KeyCode::Char('s'), KeyCode::Char('=')],
        label: "Down, s, =",
        hint: Some("↓/s equal"),
        action: EQUAL,
        help: "equally traversable (t = 0)",
    },
    Binding {
        keys: &[KeyCode::Char('x')],
        label: "x",
        hint: Some("x skip"),
        action: Action::Answer(Answer::Skip),
        help: "skip: can't tell (recorded, never trained on)",
    },
    Binding {
        keys: &[KeyCode::Char('u')],
        label: "u",
        hint: Some("u undo"),
        action: Action::Undo,
        help: "undo this session's latest label (repeatable); its pair comes back",
    },
    Binding {
        keys: &[KeyCode::Char('['), KeyCode::PageUp],
        label: "[, PageUp",
        hint: Some("[ ] review"),
        action: Action::Back,
        help: "back to this session's previous label (answer again to re-label)",
    },
    Binding {
        keys: &[KeyCode::Char(']'), KeyCode::PageDown],
        label: "], PageDown",
        hint: None,
        action: Action::Forward,
        help: "forward again, and on to the next new pair",
    },
    Binding {
        keys: &[KeyCode::Char('z')],
        label: "z",
        hint: Some("z zoom"),
        action: Action::ToggleLoupe,
        help: "zoom loupe around each point on/off",
    },
    Binding {
        keys: &[KeyCode::Char('?')],
        label: "?",
        hint: Some("? help"),
        action: Action::ToggleHelp,
        help: "this help on/off",
    },
    Binding {
        keys: &[KeyCode::Char('q')],
        label: "q, Ctrl-C",
        hint: Some("q quit"),
        action: Action::Quit,
        help: "quit (every label is already on disk)",
    },
];

/// The action for a key event, if any. Releases and repeats from terminals that report them are
/// ignored so one press labels one pair.
pub fn action_for(key: KeyEvent) -> Option<Action> {
    if key.kind != KeyEventKind::Press {
        return None;
    }
    if key.modifiers.contains(KeyModifiers::CONTROL) {
        return matches!(key.code, KeyCode::Char('c') | KeyCode::Char('d')).then_some(Action::Quit);
    }
    if key.modifiers.contains(KeyModifiers::ALT) {
        return None;
    }
    // Caps lock: treat `A` as `a`, but keep `?` and `=` as they are.
    let code = match key.code {
        KeyCode::Char(c) if c.is_ascii_uppercase() => KeyCode::Char(c.to_ascii_lowercase()),
        other => other,
    };
    KEYS.iter()
        .find(|b| b.keys.contains(&code))
        .map(|b| b.action)
}

/// The key table as Markdown (for docs/labeling.md and the README).
pub fn markdown_table() -> String {
    let mut out = String::from("| Keys | Action |\n|---|---|\n");
    for b in KEYS {
        out.push_str(&format!("| {} | {} |\n", b.label, b.help));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn press(code: KeyCode) -> KeyEvent {
        KeyEvent::new(code, KeyModifiers::NONE)
    }

    #[test]
    fn arrows_and_letters_give_the_paper_ordinals() {
        assert_eq!(action_for(press(KeyCode::Left)), Some(A_MORE));
        assert_eq!(action_for(press(KeyCode::Char('a'))), Some(A_MORE));
        assert_eq!(action_for(press(KeyCode::Right)), Some(B_MORE));
        assert_eq!(action_for(press(KeyCode::Char('d'))), Some(B_MORE));
        for c in [KeyCode::Down, KeyCode::Char('s'), KeyCode::Char('=')] {
            assert_eq!(action_for(press(c)), Some(EQUAL));
        }
        assert_eq!(
            action_for(press(KeyCode::Char('x'))),
            Some(Action::Answer(Answer::Skip))
        );
        assert_eq!(action_for(press(KeyCode::Char('D'))), Some(B_MORE));
    }

    #[test]
    fn navigation_quit_and_unknown_keys() {
        assert_eq!(action_for(press(KeyCode::Char('u'))), Some(Action::Undo));
        assert_eq!(action_for(press(KeyCode::PageUp)), Some(Action::Back));
        assert_eq!(action_for(press(KeyCode::Char(']'))), Some(Action::Forward));
        assert_eq!(action_for(press(KeyCode::Char('q'))), Some(Action::Quit));
        let ctrl_c = KeyEvent::new(KeyCode::Char('c'), KeyModifiers::CONTROL);
        assert_eq!(action_for(ctrl_c), Some(Action::Quit));
        // Ctrl-A must not label.
        let ctrl_a = KeyEvent::new(KeyCode::Char('a'), KeyModifiers::CONTROL);
        assert_eq!(action_for(ctrl_a), None);
        assert_eq!(action_for(press(KeyCode::Char('k'))), None);
        let release = KeyEvent::new_with_kind(
            KeyCode::Char('a'),
            KeyModifiers::NONE,
            KeyEventKind::Release,
        );
        assert_eq!(action_for(release), None);
    }

    #[test]
    fn every_action_has_a_key_and_no_key_is_bound_twice() {
        let mut seen = std::collections::HashSet::new();
        for b in KEYS {
            assert!(!b.keys.is_empty());
            for k in b.keys {
                assert!(seen.insert(*k), "{k:?} bound twice");
                assert_eq!(action_for(press(*k)), Some(b.action));
            }
        }
        let table = markdown_table();
        assert!(table.contains("| Left, a | A is more traversable (t = -1) |"));
    }
}

#[cfg(test)]
mod doc_tests {
    #[test]
    fn docs_key_table_matches_the_key_table() {
        let doc = std::fs::read_to_string(
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("docs/labeling.md"),
        )
        .expect("docs/labeling.md");
        assert!(
            doc.contains(&super::markdown_table()),
            "docs/labeling.md's key table is out of date; paste keys::markdown_table():\n{}",
            super::markdown_table()
        );
    }
}
