//! The seed contract: every seed of a run, derived from one master seed.
//!
//! Reproducibility across processes rests on each process deriving its
//! seeds by the same rules from what it is told. This module holds all of
//! them, so that they live in one place:
//!
//! | seed | derived by | from | used by |
//! |---|---|---|---|
//! | episode `k`'s seed | [`derive_seed`]`(master, `[`SeedUse::Episode`]`, k)` | the experiment's master seed | the learner, which sends it in [`EpisodeRequest::seed`](crate::EpisodeRequest::seed) |
//! | GP training of iteration `k` | [`derive_seed`]`(master, `[`SeedUse::Train`]`, k)` | the master seed | the learner (training restarts) |
//! | policy search of iteration `k` | [`derive_seed`]`(master, `[`SeedUse::Policy`]`, k)` | the master seed | the learner (initialisation, restarts) |
//! | the runner's random actions | [`random_action_seed`]`(episode seed)` | the request's seed | the policy runner: the action of step `t` is drawn from `ChaCha8Rng::seed_from_u64(seed)` on stream `t` (so it depends only on the seed and `t`) |
//! | the plant's noise in an episode | [`plant_noise_seed`]`(plant seed, episode seed)` | the plant's own seed (`--seed`) and the request's seed | the simulators' `reset` |
//! | the plant's noise before the first episode | the plant seed itself (valve), [`plant_noise_seed`]`(plant seed, 0)` (Robotino) | the plant's own seed | the simulators' constructors |
//!
//! The runner and the plant both start from the episode request's seed; the
//! derivations decorrelate their streams (the runner's xors a tag, the
//! plant's mixes in its own seed), so the random actions are unrelated to
//! the noise. The learner's three uses have distinct tags, so their streams
//! are unrelated too.
//!
//! Every derivation is [SplitMix64](https://prng.di.unimi.it/splitmix64.c)
//! ([`splitmix64`]), bit for bit. **Changing any function here, a tag, or
//! the way a caller combines them changes the results of every run**: old
//! logs would no longer re-learn to the same result and two processes of
//! different builds would disagree. The unit tests pin the exact values.
//!
//! Plain arithmetic on `u64`: no transport, no allocation.

/// What a seed derived from the master seed is for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[non_exhaustive]
pub enum SeedUse {
    /// The seed of the `k`-th episode (plant noise, random actions).
    Episode,
    /// GP training restarts of learning iteration `k`.
    Train,
    /// Policy initialisation and restarts of learning iteration `k`.
    Policy,
}

impl SeedUse {
    /// The tag xored into the master seed: the use's name in ASCII, big
    /// endian (`"episode"`, `"train"`, `"policy"`).
    pub const fn tag(self) -> u64 {
        match self {
            SeedUse::Episode => 0x0065_7069_736f_6465, // "episode"
            SeedUse::Train => 0x0000_0074_7261_696e,   // "train"
            SeedUse::Policy => 0x0000_706f_6c69_6379,  // "policy"
        }
    }
}

/// The tag xored into an episode seed before the runner's derivation
/// (`"runner"` in ASCII, big endian).
pub const RUNNER_TAG: u64 = 0x7275_6E6E_6572;

/// SplitMix64's output function of state `x` (its increment added first):
/// the standard generator's first output when seeded with `x`.
pub const fn splitmix64(x: u64) -> u64 {
    let mut z = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The seed for `what` number `index`, from the master seed:
/// `splitmix64(splitmix64(master ^ tag) ^ index)`, so the streams of
/// different uses and indices are unrelated.
pub const fn derive_seed(master: u64, what: SeedUse, index: u64) -> u64 {
    splitmix64(splitmix64(master ^ what.tag()) ^ index)
}

/// The seed of the runner's random-action stream for an episode seed:
/// `splitmix64(episode_seed ^ RUNNER_TAG)`, decorrelated from the plant's
/// noise, which is seeded from the same episode seed.
pub const fn random_action_seed(episode_seed: u64) -> u64 {
    splitmix64(episode_seed ^ RUNNER_TAG)
}

/// The noise seed of an episode of a plant whose own seed is `plant_seed`:
/// `splitmix64(plant_seed ^ splitmix64(episode_seed))`. With the same two
/// seeds an episode's noise is the same; a different plant seed gives
/// independent noise.
pub const fn plant_noise_seed(plant_seed: u64, episode_seed: u64) -> u64 {
    splitmix64(plant_seed ^ splitmix64(episode_seed))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `derive_seed(master, use, index)` as computed by the learner's own
    /// copy before the move (`learner/src/experiment.rs` at d7158b8).
    const DERIVED: [(u64, SeedUse, u64, u64); 126] = [
        (0, SeedUse::Episode, 0, 0x757443bc0eacbed2),
        (0, SeedUse::Episode, 1, 0x70316dbbf591134c),
        (0, SeedUse::Episode, 2, 0x4cd219aca48abd04),
        (0, SeedUse::Episode, 9, 0x3a91750c1f2e5159),
        (0, SeedUse::Episode, 1000, 0x4e283050ace19805),
        (0, SeedUse::Episode, u64::MAX, 0xd9e3ffada0de93db),
        (0, SeedUse::Train, 0, 0x4949ac289a5306ed),
        (0, SeedUse::Train, 1, 0x16f50c7bf13f21ec),
        (0, SeedUse::Train, 2, 0xe2c443b079be62b9),
        (0, SeedUse::Train, 9, 0x6fd57149b3e76977),
        (0, SeedUse::Train, 1000, 0x06d99bc2db08c3b8),
        (0, SeedUse::Train, u64::MAX, 0x2c6efd2c59f1157e),
        (0, SeedUse::Policy, 0, 0x048fef4a237e6db9),
        (0, SeedUse::Policy, 1, 0x0c5cb69ad9cbc424),
        (0, SeedUse::Policy, 2, 0x20a7387dac4f3559),
        (0, SeedUse::Policy, 9, 0x1169ba49abbe48f1),
        (0, SeedUse::Policy, 1000, 0x6bf52fbcca2d39d7),
        (0, SeedUse::Policy, u64::MAX, 0x2579e45fccdf3510),
        (1, SeedUse::Episode, 0, 0xe9ea2362fcb18956),
        (1, SeedUse::Episode, 1, 0xc278d45aadb99d09),
        (1, SeedUse::Episode, 2, 0x9f1a6c6177a91ff9),
        (1, SeedUse::Episode, 9, 0x0bf8bf1c8d039032),
        (1, SeedUse::Episode, 1000, 0xa4f01dba603563f2),
        (1, SeedUse::Episode, u64::MAX, 0x4bf2489542d11011),
        (1, SeedUse::Train, 0, 0xf58bd8c5fd5490ce),
        (1, SeedUse::Train, 1, 0xfc789edb7c55032d),
        (1, SeedUse::Train, 2, 0x4171b8b68da6f323),
        (1, SeedUse::Train, 9, 0x52fa70836df5bd32),
        (1, SeedUse::Train, 1000, 0xb245b8c0468bac10),
        (1, SeedUse::Train, u64::MAX, 0xff5c2ac5b125cf7d),
        (1, SeedUse::Policy, 0, 0x0a6a61d3b352c427),
        (1, SeedUse::Policy, 1, 0x1270e2106a2bce60),
        (1, SeedUse::Policy, 2, 0x51ec202b829d2331),
        (1, SeedUse::Policy, 9, 0x603cc59cd4baab07),
        (1, SeedUse::Policy, 1000, 0x9bbff7e59f3b9df5),
        (1, SeedUse::Policy, u64::MAX, 0xb30536c29b75b004),
        (2, SeedUse::Episode, 0, 0xeacf89a63bcea983),
        (2, SeedUse::Episode, 1, 0x62f3ce34928ffce7),
        (2, SeedUse::Episode, 2, 0xe8e893302c0fee30),
        (2, SeedUse::Episode, 9, 0xb8c3a75fabbc8d9b),
        (2, SeedUse::Episode, 1000, 0xaa801cab84db87ee),
        (2, SeedUse::Episode, u64::MAX, 0x5897be13db7b6ae5),
        (2, SeedUse::Train, 0, 0x95b508c603e138ec),
        (2, SeedUse::Train, 1, 0xd940294b8be39f62),
        (2, SeedUse::Train, 2, 0x56a5a8032a3f1842),
        (2, SeedUse::Train, 9, 0xb9f23bc214e954d2),
        (2, SeedUse::Train, 1000, 0x542b4e50c25e831f),
        (2, SeedUse::Train, u64::MAX, 0x49d86244c3a761a2),
        (2, SeedUse::Policy, 0, 0x60585ca4b6b4feb6),
        (2, SeedUse::Policy, 1, 0x4bf1e6ef3fc0bca8),
        (2, SeedUse::Policy, 2, 0xb31c5fcce87a7ee0),
        (2, SeedUse::Policy, 9, 0x5d3b5a1d9316d86a),
        (2, SeedUse::Policy, 1000, 0x58dbab145ba1196f),
        (2, SeedUse::Policy, u64::MAX, 0x7d85f59648569c64),
        (7, SeedUse::Episode, 0, 0x90878cf9f6a1c6b5),
        (7, SeedUse::Episode, 1, 0xc7babfc18bdb25ff),
        (7, SeedUse::Episode, 2, 0xc6a48f9e66a836e0),
        (7, SeedUse::Episode, 9, 0x72a9b38b5494185f),
        (7, SeedUse::Episode, 1000, 0xb2e0bc1560d70fe5),
        (7, SeedUse::Episode, u64::MAX, 0x840b5baf15f30f51),
        (7, SeedUse::Train, 0, 0xbc99d71c4e4ee61b),
        (7, SeedUse::Train, 1, 0x47eecf3163f9ab56),
        (7, SeedUse::Train, 2, 0xda8a27cfec2a68ba),
        (7, SeedUse::Train, 9, 0x645828f08f51d92d),
        (7, SeedUse::Train, 1000, 0x764c5f75353a2565),
        (7, SeedUse::Train, u64::MAX, 0x18ab1a5707926b50),
        (7, SeedUse::Policy, 0, 0xbaa37d6e40457b04),
        (7, SeedUse::Policy, 1, 0x9d3a226949893493),
        (7, SeedUse::Policy, 2, 0x438bc206d675e433),
        (7, SeedUse::Policy, 9, 0xd80e75d0ce083cc4),
        (7, SeedUse::Policy, 1000, 0x20ce6bac7a411a42),
        (7, SeedUse::Policy, u64::MAX, 0x6fac92cce9672ede),
        (42, SeedUse::Episode, 0, 0x4ff60d09096520da),
        (42, SeedUse::Episode, 1, 0x99aefb5dd84a22d4),
        (42, SeedUse::Episode, 2, 0x7964c5e06b0b7847),
        (42, SeedUse::Episode, 9, 0x6a0c7c6b2ec25f91),
        (42, SeedUse::Episode, 1000, 0x742e93dfe070fbb3),
        (42, SeedUse::Episode, u64::MAX, 0x648e330b2210623d),
        (42, SeedUse::Train, 0, 0xff5bcff8a71c4ae2),
        (42, SeedUse::Train, 1, 0xb742caa370950b9a),
        (42, SeedUse::Train, 2, 0xe4ba9bc22120b849),
        (42, SeedUse::Train, 9, 0x39f2da0f92c3fe26),
        (42, SeedUse::Train, 1000, 0x073ed21b0fab5a08),
        (42, SeedUse::Train, u64::MAX, 0xee9468f46bedbd8d),
        (42, SeedUse::Policy, 0, 0x9561c11f3e7dffdf),
        (42, SeedUse::Policy, 1, 0xf3dbbb9bcb2d295d),
        (42, SeedUse::Policy, 2, 0x86bc5df782c634c1),
        (42, SeedUse::Policy, 9, 0x7827e7c644b63303),
        (42, SeedUse::Policy, 1000, 0xaa2692426bfff51c),
        (42, SeedUse::Policy, u64::MAX, 0x4cfcbad4618446df),
        (20261213, SeedUse::Episode, 0, 0xb0826d9bbfc1e936),
        (20261213, SeedUse::Episode, 1, 0x001237776720479b),
        (20261213, SeedUse::Episode, 2, 0xaa474d009fd61d44),
        (20261213, SeedUse::Episode, 9, 0xd005d35b40aeb113),
        (20261213, SeedUse::Episode, 1000, 0xe61af6a78b422c11),
        (20261213, SeedUse::Episode, u64::MAX, 0xd494413bffd5f68f),
        (20261213, SeedUse::Train, 0, 0xeee560638c671391),
        (20261213, SeedUse::Train, 1, 0x0ed9d58b0236925f),
        (20261213, SeedUse::Train, 2, 0xff15552c2cecc009),
        (20261213, SeedUse::Train, 9, 0xccb90abe2dc0c1ed),
        (20261213, SeedUse::Train, 1000, 0xe965891c3c1ef425),
        (20261213, SeedUse::Train, u64::MAX, 0x47c47ba70b923aa6),
        (20261213, SeedUse::Policy, 0, 0xb761cc4f493c1a10),
        (20261213, SeedUse::Policy, 1, 0x0cb180898b73841f),
        (20261213, SeedUse::Policy, 2, 0x811dbd26d7b3e47a),
        (20261213, SeedUse::Policy, 9, 0xd75d6fb2446dbad4),
        (20261213, SeedUse::Policy, 1000, 0xd316b398ef89748f),
        (20261213, SeedUse::Policy, u64::MAX, 0x3ab8b3abea9c8fb2),
        (u64::MAX, SeedUse::Episode, 0, 0xd2eef3b516f1dc4e),
        (u64::MAX, SeedUse::Episode, 1, 0x829ccf68e8a3a07b),
        (u64::MAX, SeedUse::Episode, 2, 0x2ffdbcd2c8b1a6ef),
        (u64::MAX, SeedUse::Episode, 9, 0x12d21b61dcaec58f),
        (u64::MAX, SeedUse::Episode, 1000, 0x23daba4296240102),
        (u64::MAX, SeedUse::Episode, u64::MAX, 0xe53a0ca9a856d585),
        (u64::MAX, SeedUse::Train, 0, 0x04e40418bc1b3dc0),
        (u64::MAX, SeedUse::Train, 1, 0xa9cbfdb07e24d205),
        (u64::MAX, SeedUse::Train, 2, 0x6166d389e0c9745a),
        (u64::MAX, SeedUse::Train, 9, 0x2d8ad3042d49d480),
        (u64::MAX, SeedUse::Train, 1000, 0x26fc4e56aa97f9e2),
        (u64::MAX, SeedUse::Train, u64::MAX, 0x05b3ccdf80378b34),
        (u64::MAX, SeedUse::Policy, 0, 0xe849824361d50259),
        (u64::MAX, SeedUse::Policy, 1, 0xeb5a90eddb8bd8d6),
        (u64::MAX, SeedUse::Policy, 2, 0x6498fdac843c3d2b),
        (u64::MAX, SeedUse::Policy, 9, 0x730369b093a29835),
        (u64::MAX, SeedUse::Policy, 1000, 0x9f0ad42c8940e9d1),
        (u64::MAX, SeedUse::Policy, u64::MAX, 0xd77793b614f2fb82),
    ];

    /// `random_action_seed(episode seed)` as computed by the policy runner's
    /// copy before the move (`policy-runner/src/policy.rs` at d7158b8).
    const RUNNER: [(u64, u64); 7] = [
        (0, 0x4665d1631d05c3c0),
        (1, 0xcf3cea8db7ec2c1e),
        (2, 0x66c9d78cf80d6612),
        (7, 0x31acdc33d660961f),
        (42, 0xa920f7f530646659),
        (0x0123_4567_89ab_cdef, 0x147febad5771a9b2),
        (u64::MAX, 0x1d47f3ac6c2c4858),
    ];

    /// `episode_seed(plant seed, episode seed)` as computed by the valve's
    /// and the Robotino's copies before the move (identical; `sim-valve/src/plant.rs`
    /// and `sim-robotino/src/plant.rs` at d7158b8).
    const PLANT: [(u64, u64, u64); 35] = [
        (0, 0, 0xa706dd2f4d197e6f),
        (0, 1, 0x5e41ab087439611e),
        (0, 2, 0x64684c4f0fd784b4),
        (0, 7, 0xb8b4c2977eabce45),
        (0, 42, 0x57e1faba65107204),
        (0, 0x0123_4567_89ab_cdef, 0x021c88d0a3fd73b6),
        (0, u64::MAX, 0x5dc20aa7b2a27137),
        (1, 0, 0x08b4fda8c892b50e),
        (1, 1, 0xe9fd6049d65af21e),
        (1, 2, 0xe06dd043328bd285),
        (1, 7, 0x3d41bf495cd3075f),
        (1, 42, 0xf34fe9248c9342e5),
        (1, 0x0123_4567_89ab_cdef, 0xd414adf34261bd2a),
        (1, u64::MAX, 0x68631d79eead940d),
        (7, 0, 0x64bf61b512ffabe7),
        (7, 1, 0x7716da39cba275b2),
        (7, 2, 0x1b9730bf3fc5de36),
        (7, 7, 0x3a3bfc2bf948c770),
        (7, 42, 0x16062d6c1339e500),
        (7, 0x0123_4567_89ab_cdef, 0x3a37fde277095a21),
        (7, u64::MAX, 0x19f20a9bb46150b6),
        (12345, 0, 0x7a52563b68feef07),
        (12345, 1, 0x13fc06247e2add28),
        (12345, 2, 0x2b5b5f81501f74ef),
        (12345, 7, 0x19bd65d14c45ecf7),
        (12345, 42, 0xcbf6b25960247d3b),
        (12345, 0x0123_4567_89ab_cdef, 0x6cc97718a0a348d2),
        (12345, u64::MAX, 0xadb279c329131973),
        (u64::MAX, 0, 0x2dd82c88fa32b270),
        (u64::MAX, 1, 0xa562df66c82c649a),
        (u64::MAX, 2, 0xfc071b2cceca31ad),
        (u64::MAX, 7, 0xa9a96b699dc41760),
        (u64::MAX, 42, 0xcc340ae644c83c33),
        (u64::MAX, 0x0123_4567_89ab_cdef, 0x8128563c99490a49),
        (u64::MAX, u64::MAX, 0x6309143e67a47936),
    ];

    #[test]
    fn derived_seeds_are_pinned() {
        for (master, what, index, expected) in DERIVED {
            assert_eq!(
                derive_seed(master, what, index),
                expected,
                "derive_seed({master}, {what:?}, {index})"
            );
        }
    }

    #[test]
    fn runner_seeds_are_pinned() {
        for (episode, expected) in RUNNER {
            assert_eq!(
                random_action_seed(episode),
                expected,
                "random_action_seed({episode})"
            );
        }
    }

    #[test]
    fn plant_noise_seeds_are_pinned() {
        for (plant, episode, expected) in PLANT {
            assert_eq!(
                plant_noise_seed(plant, episode),
                expected,
                "plant_noise_seed({plant}, {episode})"
            );
        }
    }

    #[test]
    fn splitmix64_is_the_reference_generator() {
        // The first outputs of Vigna's splitmix64.c seeded with 0: the state
        // advances by the increment, and `splitmix64(state)` adds it again.
        assert_eq!(splitmix64(0), 0xe220_a839_7b1d_cdaf);
        assert_eq!(splitmix64(0x9E37_79B9_7F4A_7C15), 0x6e78_9e6a_a1b9_65f4);
    }

    #[test]
    fn tags_spell_their_use() {
        let text = |tag: u64| {
            let bytes = tag.to_be_bytes();
            String::from_utf8(bytes.into_iter().skip_while(|&b| b == 0).collect()).unwrap()
        };
        assert_eq!(text(SeedUse::Episode.tag()), "episode");
        assert_eq!(text(SeedUse::Train.tag()), "train");
        assert_eq!(text(SeedUse::Policy.tag()), "policy");
        assert_eq!(text(RUNNER_TAG), "runner");
    }

    #[test]
    fn the_runner_and_the_plant_streams_differ() {
        // Both start from the same episode seed and must not coincide.
        for (plant, episode, _) in PLANT {
            assert_ne!(
                random_action_seed(episode),
                plant_noise_seed(plant, episode)
            );
        }
    }
}
