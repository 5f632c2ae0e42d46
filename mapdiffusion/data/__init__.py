"""Data: readers for real maps and tracks (Argoverse 2, nuScenes/ScenarioNet, CommonRoad) into one schema,
and ego-centric map patches in the online-mapping convention."""
