name: green_bottle
known: false
description: large green plastic bottle; plain body with moulded ribs
outline: {kind: rect, size_mm: [86, 220]}
visual: {kind: plain, base: 95, contrast: 0.12}
tactile: {kind: ridges, amplitude_mm: 0.05, period_mm: 3.0, angle_deg: 0, roughness_mm: 0.03}
