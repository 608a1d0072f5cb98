// The test oracle of tools/rvo_fork_fixture.py: one 2-agent step of the mit-acl RVO2 fork (Python-RVO2
// @56b2451, Apache-2.0) per stdin line of 16 numbers: p0 v0 r0 p1 v1 prefvel1 r1 maxspeed1 c
// time_horizon dt; prints agent 1's new position and velocity as hex floats (%a).
#include <cstdio>
#include <cstdlib>
#include <cmath>
#include <limits>
#include "RVO.h"
int main() {
  double a[16];
  char buf[4096];
  while (fgets(buf, sizeof buf, stdin)) {
    char *s = buf, *e;
    for (int i = 0; i < 16; ++i) { a[i] = strtod(s, &e); s = e; }
    // a[0..4]: p0 v0 r0 | a[5..12]: p1 v1 pv1 r1 vmax1 | a[13..15]: c th dt
    RVO::RVOSimulator sim((float)a[15], std::numeric_limits<float>::infinity(), 4, (float)a[14], (float)a[14], 0.0f, 0.0f);
    sim.addAgent(RVO::Vector2(0.0f, 0.0f));
    sim.addAgent(RVO::Vector2(0.0f, 0.0f));
    sim.setAgentPosition(0, RVO::Vector2((float)a[0], (float)a[1]));
    sim.setAgentVelocity(0, RVO::Vector2((float)a[2], (float)a[3]));
    sim.setAgentRadius(0, (float)a[4]);
    sim.setAgentMaxSpeed(0, 1.0f);
    sim.setAgentPrefVelocity(0, RVO::Vector2(0.0f, 0.0f));
    sim.setAgentPosition(1, RVO::Vector2((float)a[5], (float)a[6]));
    sim.setAgentVelocity(1, RVO::Vector2((float)a[7], (float)a[8]));
    sim.setAgentPrefVelocity(1, RVO::Vector2((float)a[9], (float)a[10]));
    sim.setAgentRadius(1, (float)a[11]);
    sim.setAgentMaxSpeed(1, (float)a[12]);
    sim.setAgentCollabCoeff(1, (float)a[13]);
    sim.doStep();
    RVO::Vector2 p = sim.getAgentPosition(1), v = sim.getAgentVelocity(1);
    printf("%a %a %a %a\n", (double)p.x(), (double)p.y(), (double)v.x(), (double)v.y());
  }
  return 0;
}
