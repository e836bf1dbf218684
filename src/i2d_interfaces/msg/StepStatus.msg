# One simulation tick of the sim_bridge (20 Hz). Same stamp as the camera frame of that tick.
std_msgs/Header header

string scenario
uint32 episode            # episode counter since the bridge started (1 = first)
uint32 step               # tick index inside the episode, 0 at reset
bool plan_due             # this tick starts a policy step: planners plan on this frame

# Reward of the transition that led to this tick (paper eq. reward_function), term by term.
# reward = reward_progress + reward_collision + reward_lateral + reward_alive; 0 at step 0.
float32 reward
float32 reward_progress   # v_ego . u_highway * dt (m)
float32 reward_collision  # -xi1 * 10 on a collision tick, else 0
float32 reward_lateral    # -xi2 * |dY| of the action in effect
float32 reward_alive      # +c (1)
float64 episode_return    # sum of reward since reset

bool collision            # the ego collided this tick
bool off_road             # the ego's body left the road's outer bounds this tick
uint32 infractions        # collisions + off-road events so far in the episode
float32 route_completion  # progress along the route, 0..1
float32 distance_driven   # metres driven since reset (path length)
float32 lane_offset       # signed lateral offset of the ego from its lane's centre (m, + = left)
float32 heading_error     # ego heading minus the lane's heading (rad, + = turned left)
uint8 lane_index          # the ego's lane, 0 = leftmost
uint8 lane_count          # lanes of the road at the ego
float32 lane_width        # width of the ego's lane (m)
float32 speed             # ego speed (m/s)

bool terminated           # collision or off-road: the episode ended
bool truncated            # route end or time limit
string end_reason         # '', 'collision', 'off_road', 'route_complete', 'time_limit'
uint32 lockstep_timeouts  # ticks so far in the episode stepped without an answer in time
