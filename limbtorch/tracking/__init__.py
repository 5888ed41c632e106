"""A loose-limbed body model inferred by particle belief propagation, fed by limbtorch's evidence and proposals.

The body is a tree of parts (the torso is the root; head, upper arms, thighs hang from it; lower arms and calves
from those). Each part's state is a centre (the midpoint of its proximal and distal joints) and a rotation
(columns ``e1, e2, e3``, ``e3`` = axis, as in ``limbtorch.body``). Neighbours are tied by soft joints: the joint
seen from the parent (a point fixed in the parent's frame) and from the child (fixed in the child's frame) should
coincide, up to a Gaussian of ``joint_sigma_m`` (Sigal et al. 2004's loose-limbed model, learned from mocap).

Inference is particle belief propagation (Ihler & McAllester 2009) in the spirit of the non-parametric BP of
Sigal et al. (2003, 2004): every part holds S particles; one iteration computes exact sum-product messages on the
tree between the particle sets (importance-corrected by a kernel estimate of each set's proposal density), then
redraws every part's particles from a mixture of its belief (resampled and jittered, with a shrinking kernel) and
its neighbours' messages (a neighbour's particle, drawn by its cavity weight, and a joint angle seen in training
place the part at that neighbour's joint). Everything is batched over (*, P, S): leading dims are frames and
independent runs, P parts, S particles; loops run only over tree levels and iterations.

References:
    Sigal, Bhatia, Roth, Black, Isard. Tracking loose-limbed people. CVPR 2004.
    Sigal, Isard, Sigelman, Black. Attractive people: assembling loose-limbed models using non-parametric
    belief propagation. NIPS 2003.
    Ihler, McAllester. Particle belief propagation. AISTATS 2009.
"""

from limbtorch.tracking.body_model import BodyModel, fit_body_model
from limbtorch.tracking.bp import belief_propagation, kernel_log_density, resample, run_particle_bp
from limbtorch.tracking.evidence import score_limbs, silhouette_coverage
from limbtorch.tracking.particles import (
    Particles,
    perturb_rotations,
    random_rotations,
    rotations_from_axes,
    uniform_particles,
)

__all__ = ["BodyModel", "Particles", "belief_propagation", "fit_body_model", "kernel_log_density", "perturb_rotations",
           "random_rotations", "resample", "rotations_from_axes", "run_particle_bp", "score_limbs",
           "silhouette_coverage", "uniform_particles"]
