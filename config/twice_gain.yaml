# A plant with twice the default melt-pool gain: the interior area grows as ~P^6 about
# 250 W (1.02 px/W against the default plant's 0.50 px/W; constant absorptivity beyond
# 220-280 W). Fitted with `pbf plant-curve --measured` to the points 40 (P / 250)^6 at
# 220, 235, 250, 265 and 280 W. At 250 W it is the default plant (the same open loop).
sim_plant:
  absorptivity_curve: 220:0.24156,235:0.290843,250:0.35,265:0.406623,280:0.469464
