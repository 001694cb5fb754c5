# One agent's decision for one step (amr_<id>/action -> sim).

std_msgs/Header header   # stamp: when the decision was made
uint16 agent_id          # robot id that decided
uint32 step              # decision step of the observation this answers
int16 choice             # 0..K-1: take candidate slot k; K: skip (no assignment)
