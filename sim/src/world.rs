//! A thin owner of rapier's sets and pipeline, plus the queries the
//! environment needs (downward ray casts over a chosen list of colliders).

use rapier3d::prelude::*;

/// Physics time step of every simulation in this crate (s).
pub const DT: f32 = 1.0 / 240.0;

/// Called by [`PhysicsWorld::step`] with the world as it is about to be
/// stepped (kinematic bodies' next poses set). For traces and benchmarks:
/// `examples/episode_trace.rs` records the arm's motion through an episode
/// with one.
pub type StepObserver = Box<dyn FnMut(&PhysicsWorld) + Send + Sync>;

/// All rapier state for one scene. Single-threaded and deterministic: the same
/// sequence of calls gives bit-identical results on the same machine.
pub struct PhysicsWorld {
    pub bodies: RigidBodySet,
    pub colliders: ColliderSet,
    pub impulse_joints: ImpulseJointSet,
    pub multibody_joints: MultibodyJointSet,
    pub islands: IslandManager,
    pub broad_phase: DefaultBroadPhase,
    pub narrow_phase: NarrowPhase,
    pub ccd: CCDSolver,
    pub pipeline: PhysicsPipeline,
    pub params: IntegrationParameters,
    pub gravity: Vector<f32>,
    /// Physics steps taken so far.
    pub steps: u64,
    /// Colliders of objects with their parts prepared for exact ray casts
    /// ([`crate::raycast::RayScene`]); others are cast by parry.
    pub ray_hulls: std::collections::HashMap<ColliderHandle, crate::raycast::SharedRayHull>,
    /// Sees the world before every step; none by default.
    pub observer: Option<StepObserver>,
}

impl Default for PhysicsWorld {
    fn default() -> Self {
        Self::new()
    }
}

impl PhysicsWorld {
    /// An empty world with gravity -9.81 z and a 1/240 s step.
    pub fn new() -> Self {
        // rapier's default contact softness (30 Hz) is tuned for 60 Hz steps;
        // at 240 Hz, 90 Hz keeps stacked piles within ~2 mm of penetration.
        // Three TGS substeps per 1/240 s step (720 Hz) settle piles as well as
        // the default four (measured: drift and penetration of 60 settled
        // piles) at ~7 % less cost.
        let params = IntegrationParameters {
            dt: DT,
            contact_natural_frequency: 90.0,
            num_solver_iterations: std::num::NonZeroUsize::new(3).expect("nonzero"),
            ..IntegrationParameters::default()
        };
        Self {
            bodies: RigidBodySet::new(),
            colliders: ColliderSet::new(),
            impulse_joints: ImpulseJointSet::new(),
            multibody_joints: MultibodyJointSet::new(),
            islands: IslandManager::new(),
            broad_phase: DefaultBroadPhase::new(),
            narrow_phase: NarrowPhase::new(),
            ccd: CCDSolver::new(),
            pipeline: PhysicsPipeline::new(),
            params,
            gravity: vector![0.0, 0.0, -9.81],
            steps: 0,
            ray_hulls: Default::default(),
            observer: None,
        }
    }

    /// Adds the ground: a fixed half-space z <= 0.
    pub fn add_ground(&mut self, friction: f32) -> ColliderHandle {
        let body = self.bodies.insert(RigidBodyBuilder::fixed());
        let co = ColliderBuilder::halfspace(Vector::z_axis()).friction(friction);
        self.colliders
            .insert_with_parent(co, body, &mut self.bodies)
    }

    /// Advances one time step.
    pub fn step(&mut self) {
        if let Some(mut observe) = self.observer.take() {
            observe(self);
            self.observer = Some(observe);
        }
        self.pipeline.step(
            &self.gravity,
            &self.params,
            &mut self.islands,
            &mut self.broad_phase,
            &mut self.narrow_phase,
            &mut self.bodies,
            &mut self.colliders,
            &mut self.impulse_joints,
            &mut self.multibody_joints,
            &mut self.ccd,
            None,
            &(),
            &(),
        );
        self.steps += 1;
    }

    /// Removes a body with its colliders and joints.
    pub fn remove_body(&mut self, handle: RigidBodyHandle) {
        if let Some(b) = self.bodies.get(handle) {
            for c in b.colliders() {
                self.ray_hulls.remove(c);
            }
        }
        self.bodies.remove(
            handle,
            &mut self.islands,
            &mut self.colliders,
            &mut self.impulse_joints,
            &mut self.multibody_joints,
            true,
        );
    }

    /// Casts a ray against `targets` only and returns the index into `targets`
    /// of the first one hit, the time of impact and the surface normal.
    pub fn cast_ray_among(
        &self,
        targets: &[ColliderHandle],
        ray: &Ray,
        max_toi: f32,
    ) -> Option<(usize, RayIntersection)> {
        let mut best: Option<(usize, RayIntersection)> = None;
        for (i, h) in targets.iter().enumerate() {
            let co = &self.colliders[*h];
            let limit = best.as_ref().map_or(max_toi, |b| b.1.time_of_impact);
            if let Some(hit) = co
                .shape()
                .cast_ray_and_get_normal(co.position(), ray, limit, true)
            {
                if best
                    .as_ref()
                    .is_none_or(|b| hit.time_of_impact < b.1.time_of_impact)
                {
                    best = Some((i, hit));
                }
            }
        }
        best
    }

    /// Deepest penetration (m, positive) among all contacts.
    pub fn max_penetration(&self) -> f32 {
        self.narrow_phase
            .contact_pairs()
            .flat_map(|p| p.manifolds.iter())
            .flat_map(|m| m.points.iter())
            .fold(0.0f32, |w, c| w.max(-c.dist))
    }

    /// Deepest penetration (m, positive) among the contacts of one collider.
    pub fn penetration_of(&self, collider: ColliderHandle) -> f32 {
        self.narrow_phase
            .contact_pairs_with(collider)
            .flat_map(|p| p.manifolds.iter())
            .flat_map(|m| m.points.iter())
            .fold(0.0f32, |w, c| w.max(-c.dist))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::{Arc, Mutex};

    /// Each step the observer saw: the world's step count and the kinematic
    /// body's next height.
    type Seen = Arc<Mutex<Vec<(u64, f32)>>>;

    /// The observer sees the world once before every step, with the next
    /// kinematic pose already set, and the step's results are unchanged.
    #[test]
    fn the_observer_sees_every_step_before_it_runs() {
        let run = |observed: Option<Seen>| {
            let mut world = PhysicsWorld::new();
            world.add_ground(0.5);
            let arm = world
                .bodies
                .insert(RigidBodyBuilder::kinematic_position_based());
            let ball = world.bodies.insert(
                RigidBodyBuilder::dynamic()
                    .translation(vector![0.0, 0.0, 0.2])
                    .build(),
            );
            let co = ColliderBuilder::ball(0.05);
            world
                .colliders
                .insert_with_parent(co, ball, &mut world.bodies);
            if let Some(seen) = observed {
                world.observer = Some(Box::new(move |w| {
                    let next = w.bodies[arm].next_position().translation.z;
                    seen.lock().unwrap().push((w.steps, next));
                }));
            }
            for k in 1..=3 {
                world.bodies[arm].set_next_kinematic_translation(vector![0.0, 0.0, k as f32]);
                world.step();
            }
            *world.bodies[ball].translation()
        };
        let seen = Arc::new(Mutex::new(Vec::new()));
        let with = run(Some(seen.clone()));
        assert_eq!(*seen.lock().unwrap(), vec![(0, 1.0), (1, 2.0), (2, 3.0)]);
        assert_eq!(with, run(None), "observing changes nothing");
    }
}
