//! `anneal/GridWorld-v0` in a real Python sidecar, stepped through the sim bridge, against the
//! Rust tabular model: every (state, action) pair of the grid, every reward and termination,
//! and the start state after each reset. Needs the project's Python (`$ANNEAL_PYTHON` or the
//! nearest `.venv`).

use anneal_gridworld::batch::{self, decode_state, CollectConfig};
use anneal_gridworld::model::{GridWorld, A};
use sim_bridge::{ActionSpace, Actions};

#[test]
fn every_transition_of_the_env_equals_the_tabular_model() {
    let world = GridWorld::paper(0.9).unwrap();
    let n = world.n_states();
    let envs = 4;
    let mut env = batch::start_env(envs, 0, None).expect("the grid-world sidecar starts");
    assert_eq!(env.spec().action, ActionSpace::Discrete { n: 4, start: 0 });
    assert_eq!(env.spec().obs.shape, vec![1]);
    assert_eq!(env.spec().max_episode_steps, None);

    // Every non-terminal (s, a), dealt round-robin to the envs. Each env walks (through
    // non-terminal cells, by the model's shortest path) to its next s, then takes a.
    let pairs: Vec<(usize, usize)> = (0..n)
        .filter(|&s| !world.is_terminal(s))
        .flat_map(|s| (0..A).map(move |a| (s, a)))
        .collect();
    let mut todo: Vec<std::collections::VecDeque<(usize, usize)>> = vec![Default::default(); envs];
    for (i, p) in pairs.iter().enumerate() {
        todo[i % envs].push_back(*p);
    }
    let first = env.reset(&vec![None; envs]).unwrap().f32().to_vec();
    let mut state: Vec<usize> = first.iter().map(|&x| decode_state(x, n).unwrap()).collect();
    assert!(
        state.iter().all(|&s| s == world.start()),
        "reset must give the start: {state:?}"
    );

    let (mut checked, mut steps, mut terminations) = (0, 0, 0);
    let mut pending: Vec<Option<(usize, usize)>> = vec![None; envs];
    while todo.iter().any(|q| !q.is_empty()) || pending.iter().any(|p| p.is_some()) {
        let mut acts = vec![0usize; envs];
        let mut taking = vec![false; envs];
        for g in 0..envs {
            if pending[g].is_none() {
                pending[g] = todo[g].pop_front();
            }
            acts[g] = match pending[g] {
                Some((s, a)) if state[g] == s => {
                    taking[g] = true;
                    a
                }
                Some((s, _)) => world.path(state[g], s).expect("every cell is reachable")[0],
                None => 0, // finished: keep stepping along (still checked)
            };
        }
        let acts_i64: Vec<i64> = acts.iter().map(|&a| a as i64).collect();
        let out = env.step(Actions::Discrete(&acts_i64)).unwrap();
        steps += 1;
        for g in 0..envs {
            let (s2, r, done) = world.step(state[g], acts[g]);
            let got = decode_state(out.next_obs.f32()[g], n).unwrap();
            let ctx = format!("env {g} state {} action {}", state[g], acts[g]);
            assert_eq!(got, s2, "{ctx}: next state");
            assert_eq!(out.reward[g], r, "{ctx}: reward");
            assert_eq!(out.terminated[g], done, "{ctx}: terminated");
            assert!(!out.truncated[g], "{ctx}: never truncated");
            assert_eq!(out.ended.contains(&g), done, "{ctx}: ended list");
            let now = decode_state(out.obs.f32()[g], n).unwrap();
            if done {
                terminations += 1;
                assert_eq!(now, world.start(), "{ctx}: the next episode starts at S");
            } else {
                assert_eq!(now, s2);
            }
            if taking[g] {
                checked += 1;
                pending[g] = None;
            }
            state[g] = now;
        }
        assert!(steps < 20_000, "the walk does not finish");
    }
    env.close().unwrap();
    assert_eq!(checked, pairs.len());
    // The four actions of each cell next to a terminal include one that enters it.
    assert!(
        terminations >= world.layout().terminals.len() * 2,
        "{terminations}"
    );
}

#[test]
fn collection_through_the_bridge_follows_the_behavior_policy() {
    let world = GridWorld::paper(0.9).unwrap();
    let behavior = batch::behavior_policy(world.n_states(), [0.1, 0.2, 0.3, 0.4]);
    let cfg = CollectConfig {
        transitions: 3000,
        envs: 3,
        seed: 5,
        python: None,
    };
    let data = batch::collect(&world, &behavior, &cfg).expect("collection through the bridge");
    assert_eq!(data.transitions.len(), 3000);
    let counts = data.pair_counts();
    let total: usize = counts.iter().flatten().sum();
    for a in 0..A {
        let freq = counts.iter().map(|c| c[a]).sum::<usize>() as f64 / total as f64;
        assert!(
            (freq - behavior[0][a]).abs() < 0.03,
            "action {a}: frequency {freq}"
        );
    }
    // Same seed, same data: the draws are the Rust side's, the env is deterministic.
    let again = batch::collect(&world, &behavior, &cfg).unwrap();
    assert_eq!(again.transitions, data.transitions);
    assert!(data.episodes() > 0);
}
