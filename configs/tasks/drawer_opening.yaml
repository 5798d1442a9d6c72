task: {name: drawer_opening}
