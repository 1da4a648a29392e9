//! Shared test fixtures.

use idp3::policy::idp3::Idp3Config;

/// A policy small enough to train in seconds: 2 U-Net levels, horizon 8, 4-d actions, 3-d state.
pub fn tiny_policy() -> Idp3Config {
    Idp3Config {
        horizon: 8,
        n_action_steps: 7,
        action_dim: 4,
        state_dim: 3,
        num_points: 32,
        encoder_hidden: 8,
        encoder_out: 8,
        encoder_stages: 2,
        state_hidden: 8,
        state_out: 8,
        down_dims: vec![16, 32],
        n_groups: 4,
        step_embed_dim: 8,
        ..Idp3Config::paper()
    }
}
