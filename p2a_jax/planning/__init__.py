"""Planning: K RRT* planners in one program, shortening, end-point approaches, corridors and the
planning budget, behind one front door, `solve`.

    rrt_star      the batched RRT* planner and its factories (make_planner, make_solver), its
                  configuration and batch loop
    rrt_geometry  the near radius, gamma and the informed hyperspheroid
    rrt_setup     the static settings and shared problem a planner batch is set up with
    rrt_tree      the tree pytrees, the loop state and path extraction
    rrt_extend    one planner's iteration: sample, steer, choose parent, add, rewire
    rrt_costs     cost propagation through rewired subtrees
    shorten       shortcutting and taut-path shortening of planned paths
    approach      straight approaches to end points that have less room than the margin
    corridor      the free corridor around a path (widening a path planned at a lowered margin)
    endpoints     check_endpoints: a start or goal the robot cannot be at, refused with the fix;
                  planner_ends: the end-point rule (an approach where an end point has less
                  room than the margin) every planning command shares
    solver        solve, PlanBudget, Solution
"""

from p2a_jax.planning.endpoints import planner_ends, with_ends
from p2a_jax.planning.solver import (
    SHARD_PLANNERS,
    PlanBudget,
    Solution,
    check_endpoints,
    scaled_iterations,
    solve,
)

__all__ = [
    "SHARD_PLANNERS",
    "PlanBudget",
    "Solution",
    "check_endpoints",
    "planner_ends",
    "scaled_iterations",
    "solve",
    "with_ends",
]
