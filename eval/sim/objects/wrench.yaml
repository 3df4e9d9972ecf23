name: wrench
known: true
description: long steel wrench; embossed marks and the shank's edges
outline: {kind: polygon, points_mm: [[-100, -13], [100, -13], [100, 13], [-100, 13]]}
visual: {kind: plain, base: 110, contrast: 0.15}
tactile: {kind: ridges, amplitude_mm: 0.10, period_mm: 2.5, angle_deg: 30, roughness_mm: 0.08}
