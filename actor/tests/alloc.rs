//! The actor's loop allocates nothing per step of its own: choosing the actions, building the
//! transitions and gathering them into the outbox's messages run in buffers kept between steps
//! (a counting allocator over every thread of the process). Encoding allocates only the `gemm`
//! crate's packing buffers, one per matrix product and thread, and the blocks of rayon's queue
//! for work handed to its pool (asserted: no more than those). The
//! simulator's step (physics and the wgpu camera) is counted apart and reported, not asserted:
//! what wgpu and Mesa allocate inside a frame is theirs.

use latentdrive_actor::agent::Agent;
use latentdrive_actor::outbox::{AckPolicy, Outbox};
use latentdrive_actor::world::World;
use latentdrive_common::config::{Config, TrackKind};
use latentdrive_common::transition::Latent;
use latentdrive_perception::LatentEncoder;
use latentdrive_policy::{NetShape, QNetwork, QPolicy};
use latentdrive_sim::Gpu;
use safetensors::{SafeTensors, tensor::TensorView};
use std::alloc::{GlobalAlloc, Layout, System};
use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

struct Counting;

static ALLOCATIONS: AtomicU64 = AtomicU64::new(0);

// SAFETY: every call is forwarded to the system allocator unchanged; the counter is atomic.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        unsafe { System.alloc(layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        unsafe { System.alloc_zeroed(layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        unsafe { System.realloc(ptr, layout, new_size) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static COUNTING: Counting = Counting;

fn allocations() -> u64 {
    ALLOCATIONS.load(Ordering::Relaxed)
}

/// A policy that always steers straight on: every weight 0, the last layer's bias favouring
/// the middle action.
fn straight_on(num_actions: usize) -> QPolicy {
    let shape = NetShape::paper(num_actions).unwrap();
    let bytes = QNetwork::new(&shape, &burn::prelude::Device::default()).to_bytes();
    let file = SafeTensors::deserialize(&bytes).unwrap();
    let last = "layers.5.bias";
    let tensors: Vec<(String, Vec<usize>, Vec<u8>)> = file
        .tensors()
        .into_iter()
        .map(|(name, view)| {
            let n = view.data().len() / 4;
            let values: Vec<f32> = (0..n)
                .map(|i| {
                    if name == last && i == num_actions / 2 {
                        1.0
                    } else {
                        0.0
                    }
                })
                .collect();
            let data = values.iter().flat_map(|v| v.to_le_bytes()).collect();
            (name, view.shape().to_vec(), data)
        })
        .collect();
    let views: Vec<(String, TensorView)> = tensors
        .iter()
        .map(|(name, shape, data)| {
            let view = TensorView::new(safetensors::Dtype::F32, shape.clone(), data).unwrap();
            (name.clone(), view)
        })
        .collect();
    QPolicy::from_bytes(&safetensors::serialize(views, None).unwrap(), &shape).unwrap()
}

#[test]
fn a_step_of_the_loop_allocates_nothing() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let mut cfg = Config::default();
    cfg.sim.track = TrackKind::Straight;
    cfg.actor.envs = 8;
    // One lane: the simulator's and the encoder's allocations counted apart (two lanes make the
    // same calls, the second lane's step beside the first lane's encode).
    cfg.actor.lanes = 1;
    let encoder = LatentEncoder::load(&root.join("models/encoder-default")).unwrap();
    let mut agent = Agent::new(&cfg, 0);
    let scenarios = agent.first_scenarios();
    let mut world = World::new(&cfg, &scenarios, encoder, Gpu::new().unwrap()).unwrap();
    agent.start(world.latents_now());
    let policy = straight_on(cfg.sim.actions.len());
    // At least once, as actors run by default: messages stay until acknowledged.
    let policy_acks = AckPolicy {
        window: cfg.actor.window_batches,
        resend_after: Duration::from_millis(cfg.actor.resend_after_ms),
    };
    let now = Instant::now();
    let mut outbox = Outbox::acknowledged(0, cfg.actor.publish_batch, 64, 0, policy_acks, now);
    let mut next: Vec<Latent> = Vec::with_capacity(agent.len());
    let (mut transitions, mut ended) = (Vec::new(), Vec::new());
    let (mut in_loop, mut in_encode, mut in_sim, mut steps) = (0u64, 0u64, 0u64, 0u64);
    for step in 0..60 {
        let a0 = allocations();
        let actions = agent.act(Some(&policy), 0.0);
        let a1 = allocations();
        world.step(actions).unwrap();
        let a2 = allocations();
        world.encode(&mut next);
        let a2b = allocations();
        transitions.clear();
        ended.clear();
        agent.observe_into(&world.infos, &mut next, 1, &mut transitions, &mut ended);
        outbox.extend(transitions.drain(..));
        // What the zenoh shell would send; the outbox keeps the buffers.
        outbox.send(now, |_| Ok::<(), ()>(())).unwrap();
        // And what the replay service would acknowledge, received and durable.
        if let Some(last) = outbox.newest() {
            outbox.on_ack(1, Some((last, last)), now);
        }
        let a3 = allocations();
        assert!(
            ended.is_empty(),
            "an episode ended on the straight road at step {step}"
        );
        // The first steps size the buffers (inference path, outbox, n-step windows).
        if step >= 10 {
            in_loop += (a1 - a0) + (a3 - a2b);
            in_encode += a2b - a2;
            in_sim += a2 - a1;
            steps += 1;
        }
    }
    let products = world.encoder().matrix_products(8) as u64;
    eprintln!(
        "{steps} steps of 8 envs: {in_loop} allocations in the actor's own loop, {in_encode} in \
         encoding (at most {products} packing buffers a step), {in_sim} in the simulator's step ({:.1} a \
         step)",
        in_sim as f64 / steps as f64
    );
    assert_eq!(
        in_loop, 0,
        "allocations in the actor's loop over {steps} steps"
    );
    // rayon's queue for work handed to its pool from outside (crossbeam's `Injector`) takes a
    // new block of 63 slots when one fills: an encode of 8 images hands over about 16 jobs, so
    // one more allocation every fourth step (measured: 83, 82, 82, 82, …). An allocation of our
    // own per step would be 50 over the window, beyond this allowance.
    let injector_blocks = steps.div_ceil(3);
    assert!(
        in_encode <= products * steps + injector_blocks,
        "{in_encode} allocations encoding over {steps} steps, more than the {products} packing \
         buffers a step and {injector_blocks} blocks of rayon's injector"
    );
    assert!(outbox.transitions >= 8 * 50, "{}", outbox.transitions);
}
