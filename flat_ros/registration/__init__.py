"""Registration API: one result type and one interface shared by FLAT, the classical baseline and every tool."""
