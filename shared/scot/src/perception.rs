//! Perception items of an S-CoT and the per-sample F1_per (scot.md section 5).
//!
//! The item space is small and closed (39 environment and lane items, 40
//! class@region pairs), so a set of items is a 128-bit mask: intersection and
//! counting cost a few instructions, and duplicates collapse by construction.

use std::fmt;

use crate::types::Scot;
use crate::vocab::{CurrentLane, Lighting, ObjectClass, Region, SideLane, Signal, Visibility, Weather, Zone};

const WEATHER_AT: usize = 0;
const LIGHTING_AT: usize = WEATHER_AT + Weather::ALL.len();
const VISIBILITY_AT: usize = LIGHTING_AT + Lighting::ALL.len();
const SIGNAL_AT: usize = VISIBILITY_AT + Visibility::ALL.len();
const ZONE_AT: usize = SIGNAL_AT + Signal::ALL.len();
const LEFT_AT: usize = ZONE_AT + Zone::ALL.len();
const CURRENT_AT: usize = LEFT_AT + SideLane::ALL.len();
const RIGHT_AT: usize = CURRENT_AT + CurrentLane::ALL.len();
const OBJECTS_AT: usize = RIGHT_AT + SideLane::ALL.len();
/// The number of distinct perception items.
pub const ITEM_COUNT: usize = OBJECTS_AT + ObjectClass::ALL.len() * Region::ALL.len();
const _: () = assert!(ITEM_COUNT <= 128);

/// One perception item.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum PerceptionItem {
    /// `env:weather=<w>`
    Weather(Weather),
    /// `env:lighting=<l>`
    Lighting(Lighting),
    /// `env:visibility=<v>`
    Visibility(Visibility),
    /// `env:signal=<s>`
    Signal(Signal),
    /// `env:zone=<z>`
    Zone(Zone),
    /// `lane:left=<side>`
    LeftLane(SideLane),
    /// `lane:current=<cur>`
    CurrentLane(CurrentLane),
    /// `lane:right=<side>`
    RightLane(SideLane),
    /// `obj:<class>@<region>`
    Object(ObjectClass, Region),
}

impl PerceptionItem {
    fn bit(self) -> usize {
        match self {
            PerceptionItem::Weather(v) => WEATHER_AT + v.index(),
            PerceptionItem::Lighting(v) => LIGHTING_AT + v.index(),
            PerceptionItem::Visibility(v) => VISIBILITY_AT + v.index(),
            PerceptionItem::Signal(v) => SIGNAL_AT + v.index(),
            PerceptionItem::Zone(v) => ZONE_AT + v.index(),
            PerceptionItem::LeftLane(v) => LEFT_AT + v.index(),
            PerceptionItem::CurrentLane(v) => CURRENT_AT + v.index(),
            PerceptionItem::RightLane(v) => RIGHT_AT + v.index(),
            PerceptionItem::Object(c, r) => OBJECTS_AT + c.index() * Region::ALL.len() + r.index(),
        }
    }

    fn from_bit(bit: usize) -> PerceptionItem {
        use PerceptionItem as P;
        match bit {
            b if b < LIGHTING_AT => P::Weather(Weather::ALL[b - WEATHER_AT]),
            b if b < VISIBILITY_AT => P::Lighting(Lighting::ALL[b - LIGHTING_AT]),
            b if b < SIGNAL_AT => P::Visibility(Visibility::ALL[b - VISIBILITY_AT]),
            b if b < ZONE_AT => P::Signal(Signal::ALL[b - SIGNAL_AT]),
            b if b < LEFT_AT => P::Zone(Zone::ALL[b - ZONE_AT]),
            b if b < CURRENT_AT => P::LeftLane(SideLane::ALL[b - LEFT_AT]),
            b if b < RIGHT_AT => P::CurrentLane(CurrentLane::ALL[b - CURRENT_AT]),
            b if b < OBJECTS_AT => P::RightLane(SideLane::ALL[b - RIGHT_AT]),
            b => {
                let o = b - OBJECTS_AT;
                P::Object(ObjectClass::ALL[o / Region::ALL.len()], Region::ALL[o % Region::ALL.len()])
            }
        }
    }
}

impl fmt::Display for PerceptionItem {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            PerceptionItem::Weather(v) => write!(f, "env:weather={v}"),
            PerceptionItem::Lighting(v) => write!(f, "env:lighting={v}"),
            PerceptionItem::Visibility(v) => write!(f, "env:visibility={v}"),
            PerceptionItem::Signal(v) => write!(f, "env:signal={v}"),
            PerceptionItem::Zone(v) => write!(f, "env:zone={v}"),
            PerceptionItem::LeftLane(v) => write!(f, "lane:left={v}"),
            PerceptionItem::CurrentLane(v) => write!(f, "lane:current={v}"),
            PerceptionItem::RightLane(v) => write!(f, "lane:right={v}"),
            PerceptionItem::Object(c, r) => write!(f, "obj:{c}@{r}"),
        }
    }
}

/// The set of perception items of one S-CoT.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub struct PerceptionItems(u128);

impl PerceptionItems {
    /// The items an S-CoT states: eight environment/lane items and one per
    /// distinct class@region of its objects.
    pub fn of(scot: &Scot) -> Self {
        let e = &scot.environment;
        let l = &scot.lanes;
        let mut set = PerceptionItems::default();
        for item in [
            PerceptionItem::Weather(e.weather),
            PerceptionItem::Lighting(e.lighting),
            PerceptionItem::Visibility(e.visibility),
            PerceptionItem::Signal(e.signal),
            PerceptionItem::Zone(e.zone),
            PerceptionItem::LeftLane(l.left),
            PerceptionItem::CurrentLane(l.current),
            PerceptionItem::RightLane(l.right),
        ] {
            set.insert(item);
        }
        for o in scot.critical_objects() {
            set.insert(PerceptionItem::Object(o.class, o.region));
        }
        set
    }

    /// Adds an item (a no-op when present).
    pub fn insert(&mut self, item: PerceptionItem) {
        self.0 |= 1u128 << item.bit();
    }

    /// Whether `item` is in the set.
    pub fn contains(&self, item: PerceptionItem) -> bool {
        self.0 & (1u128 << item.bit()) != 0
    }

    /// The number of items.
    pub fn len(&self) -> usize {
        self.0.count_ones() as usize
    }

    /// Whether the set is empty.
    pub fn is_empty(&self) -> bool {
        self.0 == 0
    }

    /// The items both sets hold.
    pub fn intersection(&self, other: &PerceptionItems) -> PerceptionItems {
        PerceptionItems(self.0 & other.0)
    }

    /// The items, in a fixed order (environment, lanes, objects).
    pub fn iter(&self) -> impl Iterator<Item = PerceptionItem> + '_ {
        (0..ITEM_COUNT).filter(|b| self.0 & (1u128 << b) != 0).map(PerceptionItem::from_bit)
    }
}

/// F1_per of one sample: 2|P∩R| / (|P|+|R|); 0 when both sets are empty.
pub fn f1_per(predicted: &PerceptionItems, reference: &PerceptionItems) -> f64 {
    let total = predicted.len() + reference.len();
    if total == 0 {
        return 0.0;
    }
    2.0 * predicted.intersection(reference).len() as f64 / total as f64
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_bit_round_trips() {
        for b in 0..ITEM_COUNT {
            assert_eq!(PerceptionItem::from_bit(b).bit(), b);
        }
        assert_eq!(ITEM_COUNT, 79);
    }

    #[test]
    fn spellings_match_the_spec() {
        assert_eq!(PerceptionItem::Signal(Signal::StopSign).to_string(), "env:signal=stop_sign");
        assert_eq!(PerceptionItem::CurrentLane(CurrentLane::Free).to_string(), "lane:current=free");
        assert_eq!(
            PerceptionItem::Object(ObjectClass::Pedestrian, Region::EgoPath).to_string(),
            "obj:pedestrian@ego_path"
        );
    }
}
