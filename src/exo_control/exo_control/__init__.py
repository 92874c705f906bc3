"""PD, SMC, fuzzy SMC and adaptive SMC joint control laws, gravity compensation (eq. 23), safety supervisor and the joint controller node."""
