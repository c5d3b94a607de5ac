//! The quality tiers of robomimic's datasets, shared by every tool that makes demonstrations.

/// A demonstration set's quality tier.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Tier {
    /// One proficient operator: near-optimal, every demo succeeds.
    Ph,
    /// Six operators, two per skill level (better, okay, worse); every demo succeeds.
    Mh,
    /// Machine-generated rollouts of graded competence: fixed length, mostly failures.
    Mg,
}

impl Tier {
    pub fn name(self) -> &'static str {
        match self {
            Tier::Ph => "ph",
            Tier::Mh => "mh",
            Tier::Mg => "mg",
        }
    }
}
