//! Helpers shared by the integration tests: a passing baseline S-CoT written as
//! text, with each line replaceable.

#![allow(dead_code)]

/// The six lines of a baseline S-CoT that passes every rule.
pub const BASE: [&str; 6] = [
    "environment: weather=clear; lighting=day; visibility=good; signal=none; zone=none",
    "critical_objects: none",
    "lanes: left=available; current=free; right=none; route=keep",
    "intention: keep_lane, keep_speed",
    "reasoning: The lane ahead is clear, so keep lane and speed.",
    "action: lateral=straight; longitudinal=keep",
];

/// Builder over [`BASE`]: each setter replaces one line's body.
#[derive(Clone)]
pub struct Text(pub [String; 6]);

pub fn base() -> Text {
    Text(BASE.map(str::to_owned))
}

impl Text {
    fn set(mut self, i: usize, key: &str, body: &str) -> Self {
        self.0[i] = format!("{key}: {body}");
        self
    }
    pub fn env(self, body: &str) -> Self {
        self.set(0, "environment", body)
    }
    pub fn objects(self, body: &str) -> Self {
        self.set(1, "critical_objects", body)
    }
    pub fn lanes(self, body: &str) -> Self {
        self.set(2, "lanes", body)
    }
    pub fn intention(self, body: &str) -> Self {
        self.set(3, "intention", body)
    }
    pub fn reasoning(self, body: &str) -> Self {
        self.set(4, "reasoning", body)
    }
    /// Sets the action line from `lateral longitudinal`.
    pub fn action(self, lateral: &str, longitudinal: &str) -> Self {
        let body = format!("lateral={lateral}; longitudinal={longitudinal}");
        self.set(5, "action", &body)
    }
    pub fn line(mut self, i: usize, raw: &str) -> Self {
        self.0[i] = raw.to_owned();
        self
    }
    pub fn render(&self) -> String {
        self.0.join("\n")
    }
}

/// An object in the spec's syntax.
pub fn obj(class: &str, region: &str, distance: &str, motion: &str) -> String {
    format!("{class}(region={region}, distance={distance}, motion={motion}, certainty=certain)")
}
