task: {name: plug_removal}
